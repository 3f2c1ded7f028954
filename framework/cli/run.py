"""``posekit run``: a combination over a dataset split, written as BOP results."""
from __future__ import annotations

from pathlib import Path

import click

from ._common import build_pipeline, combination_options


@click.command("run")
@click.option("--dataset", "dataset_dir", required=True, type=click.Path(file_okay=False), help="BOP dataset folder.")
@click.option("--split", default="test", show_default=True)
@click.option("--out", default=None, help="Results CSV (default results/{method}_{dataset}-{split}.csv).")
@click.option("--limit", type=int, default=None, help="Only the first N target images (file order).")
@combination_options
@click.option("--executor", "executor_name", type=click.Choice(["local", "processes", "ray"]), default="local",
              show_default=True,
              help="Where images are processed: here; over --workers processes of this machine (one CPU thread "
                   "each); or spread over a Ray cluster (pip install 'posekit[ray]').")
@click.option("--address", default=None,
              help="Ray cluster address (e.g. ray://head:10001 or auto); default: start a local Ray.")
@click.option("--workers", type=int, default=None, help="Worker processes or Ray workers (default: the machine's or the cluster's CPUs).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def command(dataset_dir, split, out, limit, registry, detector, pose, verifier, params, device,
            executor_name, address, workers, quiet) -> None:
    """Run detector + pose estimator + verifier on a split; resumable (reruns skip finished images)."""
    from ..datasets import BopDataset
    from ..executors import make_executor
    from ..pipeline import run_split
    from ..results import results_filename

    executor = make_executor(executor_name, address=address, workers=workers)
    dataset = BopDataset(dataset_dir)
    pipeline = build_pipeline(dataset.name, registry, detector, pose, verifier, params, device)
    out_path = Path(out) if out else Path("results") / results_filename(pipeline.label, dataset.name, split)
    click.echo(f"combination: {pipeline.label} ({executor_name} executor)", err=True)
    summary = run_split(dataset, split, pipeline, out_path, limit=limit, progress=not quiet, executor=executor)
    for line in summary.lines():
        click.echo(line)
