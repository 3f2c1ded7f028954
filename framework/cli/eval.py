"""``posekit eval``: BOP 19 scores (AR, AR_VSD, AR_MSSD, AR_MSPD, time) of a results CSV."""
from __future__ import annotations

import json
from pathlib import Path

import click

from ._common import (
    check_out_file,
    dataset_option,
    limit_option,
    posekit_command,
    quiet_option,
    show_progress,
    split_option,
)


def format_table(name: str, result, per_object: bool = False, coverage: str = "") -> str:
    """The scores as a small aligned text table."""
    time = "unknown" if result.time_per_image < 0 else f"{result.time_per_image:.3f} s"
    lines = [
        f"{'dataset':<14} {name}",
        f"{'AR':<14} {result.ar:.4f}",
        f"{'AR_VSD':<14} {result.ar_vsd:.4f}",
        f"{'AR_MSSD':<14} {result.ar_mssd:.4f}",
        f"{'AR_MSPD':<14} {result.ar_mspd:.4f}",
        f"{'time / image':<14} {time}",
        f"{'targets':<14} {result.n_targets}",
        f"{'estimates':<14} {result.n_estimates}",
    ]
    if coverage:
        lines.append(f"{'images':<14} {coverage}")
    if per_object:
        lines += [f"{'AR obj ' + str(obj):<14} {ar:.4f}" for obj, ar in sorted(result.per_object.items())]
    return "\n".join(lines)


@posekit_command(
    "eval",
    examples=[
        "posekit eval --dataset data/lmo-like --results results/oracle+ppf-masked_lmo-like-test.csv",
        "posekit eval --dataset data/lmo-like --results r.csv --limit 5 --json scores.json --per-object",
    ],
)
@dataset_option(help="BOP dataset folder (models/ or models_eval/, and the split).")
@split_option(help="Split to evaluate on.")
@click.option("--results", "results_csv", required=True, metavar="FILE",
              type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Results CSV to score (BOP format: scene_id,im_id,obj_id,score,R,t,time).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), metavar="FILE",
              help="JSON file to write the scores to (ar, ar_vsd, ar_mssd, ar_mspd, time_per_image, n_targets, "
                   "n_estimates).")
@click.option("--per-object", is_flag=True, help="Also print AR per object.")
@limit_option(help="Score the first N target images (file order), as `posekit run --limit N` ran; N >= 1.")
@quiet_option()
def command(dataset: Path, split: str, results_csv: Path, json_out: Path | None,
            per_object: bool, limit: int | None, quiet: bool) -> None:
    """Evaluate a results CSV on a dataset split exactly as the BOP Challenge (2019+) does.

    Refused (exit code 2): an empty results file, rows naming objects or scenes
    the dataset does not have. Warned about: results that cover only some of
    the target images (the others count as misses), rows of non-target images.
    The evaluation models are models_eval/ (with its models_info.json) when the
    dataset has it, else models/.
    """
    from ..datasets import BopDataset
    from ..errors import ResultsError
    from ..metrics import evaluate
    from ..metrics.evaluate import check_results
    from ..results import read_results

    if json_out is not None:
        check_out_file(json_out, "JSON file")
    ds = BopDataset(dataset)
    sp = ds.split(split)
    rows = read_results(results_csv)
    _, sep, named = results_csv.stem.partition("_")  # METHOD_DATASET-SPLIT; names may hold '-' (lmo-like)
    if sep and named != f"{ds.name}-{split}" and not named.startswith(f"{ds.name}-{split}-"):
        click.echo(f"warning: {results_csv.name} names {named!r}, evaluating on dataset {ds.name!r} split "
                   f"{split!r}", err=True)
    keys = None if limit is None else sp.target_keys()[:limit]
    check = check_results(sp, rows, ds.obj_ids, keys)
    problems = check.errors()
    if problems:
        raise ResultsError(f"{results_csv}: {problems[0]}")
    for warning in check.warnings():
        click.echo(f"warning: {results_csv}: {warning}", err=True)
    result = evaluate(ds, split, rows, progress=show_progress(quiet), keys=keys)
    coverage = f"{check.images_with_results} of {check.images} target images have results"
    click.echo(format_table(f"{ds.name} ({split})", result, per_object, coverage))
    if json_out is not None:
        from ..fileio import atomic_write

        atomic_write(json_out, json.dumps(result.as_dict(), indent=2) + "\n")
