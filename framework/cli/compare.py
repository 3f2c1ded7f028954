"""``posekit compare``: the selected hybrid against the full-scene baseline (the paper's Table 2)."""
from __future__ import annotations

import shlex
import sys
from pathlib import Path

import click

from ._common import (
    EXIT_INTERRUPTED,
    check_out_dir,
    check_out_file,
    dataset_option,
    executor_options,
    exit_for_skipped,
    limit_option,
    out_dir_option,
    param_option,
    posekit_command,
    quiet_option,
    registry_option,
    removing_new_dirs,
    show_progress,
    split_option,
)


@posekit_command(
    "compare",
    examples=[
        "posekit compare --dataset data/lmo-like --limit 5",
        "posekit compare --dataset data/lmo-like --dataset data/ycbv-like --json cmp.json --plot cmp.png",
        "posekit compare --dataset data/lmo-like --baseline-param pose.ref_stride=10 --executor processes",
    ],
    env=["POSEKIT_REGISTRY", "POSEKIT_STORE", "POSEKIT_CACHE", "POSEKIT_DISABLE_PLUGIN_AUTOLOAD"],
)
@dataset_option(multiple=True)
@split_option()
@limit_option(help="First N target images of each dataset (file order), N >= 1.")
@out_dir_option(default="results/compare",
                help="Folder for both methods' results CSVs (resumable, as `posekit run`) and overlays/.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None, metavar="FILE",
              help="JSON file to write the comparison to (AR, time per image and per stage, per method).")
@click.option("--plot", "plot_out", type=click.Path(dir_okay=False, path_type=Path), default=None, metavar="FILE",
              help="PNG file to write the AR-against-time plot to.")
@click.option("--overlays", type=click.IntRange(min=0), default=2, help="Pose overlay pictures per dataset.")
@registry_option()
@param_option(help="Hybrid parameter, KIND.KEY=VALUE, e.g. pose.icp=false (repeatable).")
@param_option(kinds=("pose",), name="baseline_params", flag="--baseline-param",
              help="Baseline (ppf-full) parameter, pose.KEY=VALUE, e.g. pose.ref_stride=10 (repeatable).")
@executor_options
@click.option("--fresh", is_flag=True, help="Start both methods' results files over.")
@click.option("--sequential", is_flag=True,
              help="Run all the baseline's images, then the hybrid's. Without it the two take turns, image by "
                   "image, so that a host's drift moves both methods' times alike.")
@quiet_option()
def command(dataset, split, limit, out_dir, json_out, plot_out, overlays, registry, params, baseline_params,
            executor_name, address, workers, fresh, sequential, quiet) -> None:
    """Run the registry's combination and ppf-full on the same test images; print AR and time.

    The hybrid is registry.toml's combination for each dataset: one without an
    entry (and no [defaults] detector) is an error, never a silent oracle.
    Exit code 3: finished, but some images were skipped.
    """
    from ..compare import compare, plot_ar_vs_time, pose_overlays, write_json
    from ..executors import make_executor
    from ..registry import Registry
    from ..runner import RunInterrupted
    from ._common import parse_params, registry_named, registry_path

    check_out_dir(out_dir, "results folder")
    for path, what in ((json_out, "JSON file"), (plot_out, "plot")):
        if path is not None:
            check_out_file(path, what)
    reg = Registry.load(registry_path(registry), required=registry_named(registry))
    executor = make_executor(executor_name, address=address, workers=workers)
    progress = show_progress(quiet)
    with removing_new_dirs(out_dir, json_out, plot_out):
        try:
            comp = compare(dataset, out_dir, registry=reg, split=split, limit=limit,
                           baseline_overrides=parse_params(baseline_params, kinds=("pose",),
                                                           flag="--baseline-param"),
                           hybrid_overrides=parse_params(params), progress=progress, executor=executor,
                           fresh=fresh, echo=lambda m: click.echo(m, err=True), interleave=not sequential)
        except RunInterrupted as stop:
            args = shlex.join(["posekit", *[a for a in sys.argv[1:] if a != "--fresh"]])
            saved = "; ".join(f"{n} image{'s' if n != 1 else ''} of {summary.out.name} (in {journal})"
                              for summary, journal, n in stop.parts)
            click.echo(f"interrupted: {saved} saved by this run; resume with: {args}", err=True)
            raise click.exceptions.Exit(EXIT_INTERRUPTED) from None
        click.echo(comp.table())
        if json_out:
            write_json(comp, json_out)
            click.echo(f"json: {json_out}")
        if plot_out:
            click.echo(f"plot: {plot_ar_vs_time(comp, plot_out)}")
        if overlays > 0:
            for path in pose_overlays(comp, dataset, out_dir / "overlays", split, overlays):
                click.echo(f"overlay: {path}")
    exit_for_skipped(comp.n_skipped)
