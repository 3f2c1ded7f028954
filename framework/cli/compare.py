"""``posekit compare``: the selected hybrid against the full-scene baseline (the paper's Table 2)."""
from __future__ import annotations

from pathlib import Path

import click


@click.command("compare")
@click.option("--dataset", "datasets", multiple=True, required=True, type=click.Path(file_okay=False),
              help="BOP dataset folder (repeatable).")
@click.option("--split", default="test", show_default=True)
@click.option("--limit", type=int, default=None, help="Only the first N target images of each dataset.")
@click.option("--out", "out_dir", default="results/compare", show_default=True, help="Folder for results CSVs.")
@click.option("--json", "json_out", default=None, help="Write the comparison as JSON here.")
@click.option("--plot", "plot_out", default=None, help="Write the AR-against-time plot (PNG) here.")
@click.option("--overlays", type=int, default=2, show_default=True, help="Pose overlay pictures per dataset.")
@click.option("--registry", default=None, help="registry.toml (default ./registry.toml).")
@click.option("--param", "params", multiple=True, metavar="KIND.KEY=VALUE", help="Hybrid parameter override.")
@click.option("--baseline-param", "baseline_params", multiple=True, metavar="pose.KEY=VALUE",
              help="Baseline (ppf-full) parameter override, e.g. pose.ref_stride=10.")
@click.option("--executor", "executor_name", type=click.Choice(["local", "processes", "ray"]), default="local",
              show_default=True, help="Where both methods process their images (see `posekit run --help`).")
@click.option("--workers", type=int, default=None, help="Worker processes or Ray workers.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def command(datasets, split, limit, out_dir, json_out, plot_out, overlays, registry, params, baseline_params,
            executor_name, workers, quiet) -> None:
    """Run the registry's combination and ppf-full on the same test images; print AR and time."""
    from ..compare import compare, plot_ar_vs_time, pose_overlays, write_json
    from ..executors import make_executor
    from ..registry import Registry
    from ._common import parse_params, registry_path

    reg = Registry.load(registry_path(registry))
    comp = compare(datasets, out_dir, registry=reg, split=split, limit=limit,
                   baseline_overrides=parse_params(baseline_params), hybrid_overrides=parse_params(params),
                   progress=not quiet, executor=make_executor(executor_name, workers=workers))
    click.echo(comp.table())
    if json_out:
        write_json(comp, json_out)
        click.echo(f"json: {json_out}")
    if plot_out:
        click.echo(f"plot: {plot_ar_vs_time(comp, plot_out)}")
    if overlays > 0:
        for path in pose_overlays(comp, datasets, Path(out_dir) / "overlays", split, overlays):
            click.echo(f"overlay: {path}")
