"""``posekit demo``: the main job on embedded synthetic data (what `make demo` runs)."""
from __future__ import annotations

import click


@click.command("demo")
def command() -> None:
    """Run the demo: for now, show the installed plugins; the pipeline arrives with later issues."""
    from ..manager import plugin_table

    click.echo("posekit demo: installed plugins")
    for rec in plugin_table().list():
        click.echo(f"  {rec.kind:9s} {rec.name:14s} {rec.summary}")
    click.echo(
        "\nStill to come (not faked here): synthetic BOP data, evaluation, PPF voting, "
        "trained detectors, and the hybrid-vs-full-scene comparison."
    )
