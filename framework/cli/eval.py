"""``posekit eval``: BOP 19 scores (AR, AR_VSD, AR_MSSD, AR_MSPD, time) of a results CSV."""
from __future__ import annotations

import json
from pathlib import Path

import click


def format_table(name: str, result, per_object: bool = False) -> str:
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
    if per_object:
        lines += [f"{'AR obj ' + str(obj):<14} {ar:.4f}" for obj, ar in sorted(result.per_object.items())]
    return "\n".join(lines)


@click.command("eval")
@click.option("--dataset", "dataset_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="BOP dataset folder (with models/ and the split).")
@click.option("--split", default="test", show_default=True, help="Split to evaluate on.")
@click.option("--results", "results_csv", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Results CSV (scene_id,im_id,obj_id,score,R,t,time).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write the scores as JSON here.")
@click.option("--per-object", is_flag=True, help="Also print AR per object.")
@click.option("--limit", type=int, default=None,
              help="Only the first N target images (file order), as `posekit run --limit N` ran.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def command(dataset_dir: Path, split: str, results_csv: Path, json_out: Path | None,
            per_object: bool, limit: int | None, quiet: bool) -> None:
    """Evaluate a results CSV on a dataset split exactly as the BOP Challenge (2019+) does."""
    from ..datasets import BopDataset
    from ..errors import ResultsError
    from ..metrics import evaluate
    from ..results import parse_results_filename, read_results

    dataset = BopDataset(dataset_dir)
    rows = read_results(results_csv)
    try:
        _, ds_name, _ = parse_results_filename(results_csv)
        if ds_name != dataset.name:
            click.echo(f"warning: {results_csv.name} names dataset {ds_name!r}, evaluating on {dataset.name!r}",
                       err=True)
    except ResultsError:
        pass  # a free-form name is fine for posekit; BOP's server needs METHOD_DATASET-SPLIT.csv
    keys = None if limit is None else dataset.split(split).target_keys()[:limit]
    result = evaluate(dataset, split, rows, progress=not quiet, keys=keys)
    click.echo(format_table(f"{dataset.name} ({split})", result, per_object))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result.as_dict(), indent=2) + "\n", encoding="utf-8")
