"""``posekit run``: a combination over a dataset split, written as BOP results."""
from __future__ import annotations

import shlex
import sys
from pathlib import Path

import click

from ._common import (
    EXIT_INTERRUPTED,
    check_out_file,
    choose_pipeline,
    combination_options,
    dataset_option,
    executor_options,
    exit_for_skipped,
    limit_option,
    out_option,
    posekit_command,
    quiet_option,
    removing_new_dirs,
    show_progress,
    split_option,
)


def _resume_command(out_path: Path) -> str:
    """The command line that resumes this run: the same one, with the output named."""
    args = [a for a in sys.argv[1:] if a != "--fresh"]
    if "--out" not in args and not any(a.startswith("--out=") for a in args):
        args += ["--out", str(out_path)]
    return shlex.join(["posekit", *args])


@posekit_command(
    "run",
    examples=[
        "posekit run --dataset data/lmo-like                      # registry.toml's combination",
        "posekit run --dataset data/lmo-like --detector oracle --limit 5 --param pose.icp=false",
        "posekit run --dataset data/lmo-like --out r.csv --executor processes --workers 2",
        "posekit run --dataset data/lmo-like --out r.csv --fresh  # start over",
    ],
    env=["POSEKIT_REGISTRY", "POSEKIT_STORE", "POSEKIT_CACHE", "POSEKIT_DISABLE_PLUGIN_AUTOLOAD"],
)
@dataset_option()
@split_option()
@out_option(help="Results CSV to write (BOP format); next to it OUT.partial (the journal while it runs), "
                 "OUT.run.json (settings and summary) and OUT.lock.",
            default=None, show_default="results/METHOD_DATASET-SPLIT.csv")
@limit_option()
@combination_options
@executor_options
@click.option("--fresh", is_flag=True, help="Start over: remove what an earlier run to --out left.")
@quiet_option()
def command(dataset, split, out, limit, registry, detector, pose, verifier, params, device,
            executor_name, address, workers, fresh, quiet) -> None:
    """Run detector + pose estimator + verifier on a split; resumable (reruns skip finished images).

    A rerun to the same --out goes on with the images not yet done, and refuses
    when the dataset, split, plugins, parameters or posekit version differ (use
    --fresh or another --out). The default --out is
    results/METHOD_DATASET-SPLIT.csv, METHOD the plugins plus a digest of the
    parameters that differ from their defaults. Exit code 3: finished, but some
    images were skipped (the summary says which and why).
    """
    from ..datasets import BopDataset
    from ..executors import make_executor
    from ..results import results_filename
    from ..runner import RunInterrupted, run_split

    ds = BopDataset(dataset)
    ds.split(split)  # a missing split is an error before the plugins are built
    pipeline, why = choose_pipeline(ds.name, registry, detector, pose, verifier, params, device)
    out_path = out if out is not None else Path("results") / results_filename(pipeline.method, ds.name, split)
    check_out_file(out_path, "results file")
    executor = make_executor(executor_name, address=address, workers=workers)
    click.echo(f"{why}, {executor_name} executor", err=True)
    with removing_new_dirs(out_path):
        try:
            summary = run_split(ds, split, pipeline, out_path, limit=limit, progress=show_progress(quiet),
                                executor=executor, fresh=fresh)
        except RunInterrupted as stop:
            done = stop.summary.n_resumed + stop.saved
            click.echo(f"interrupted: {stop.saved} image{'s' if stop.saved != 1 else ''} saved by this run "
                       f"({done} done in all, in {stop.journal}); resume with: {_resume_command(out_path)}",
                       err=True)
            raise click.exceptions.Exit(EXIT_INTERRUPTED) from None
    for line in summary.lines():
        click.echo(line)
    exit_for_skipped(len(summary.skipped))
