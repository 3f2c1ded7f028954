"""``posekit plugins``: list the registered plugins (without importing them)."""
from __future__ import annotations

import click

from ..hookspecs import PLUGIN_KINDS
from ._common import posekit_command


@posekit_command(
    "plugins",
    examples=["posekit plugins", "posekit plugins --kind pose --params",
              "POSEKIT_DISABLE_PLUGIN_AUTOLOAD=1 posekit plugins   # the built-in ones only"],
    env=["POSEKIT_DISABLE_PLUGIN_AUTOLOAD"],
)
@click.option("--kind", type=click.Choice(PLUGIN_KINDS), show_default="all", help="Only plugins of this kind.")
@click.option("--params", "show_params", is_flag=True,
              help="Also print each plugin's parameters: name, type, default, allowed values, meaning.")
def command(kind: str | None, show_params: bool) -> None:
    """List plugins: kind, name, distribution, summary (and parameters)."""
    from ..manager import plugin_table

    table = plugin_table()
    records = table.list(kind)
    rows = [("KIND", "NAME", "DISTRIBUTION", "SUMMARY")]
    rows += [(r.kind, r.name, r.distribution, r.summary + (" [trainable]" if r.trainable else "")) for r in records]
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    for row in rows:
        click.echo("  ".join(cell.ljust(w) for cell, w in zip(row[:3], widths)) + "  " + row[3])
        rec = next((r for r in records if (r.kind, r.name) == row[:2]), None)
        if show_params and rec is not None and rec.params:
            rows_p = list(rec.params.describe())
            w = [max(len(r[i]) for r in rows_p) for i in range(4)]
            for r in rows_p:
                cells = "  ".join(c.ljust(wi) for c, wi in zip(r[:4], w))
                click.echo(" " * (widths[0] + 2) + f"{cells}  {r[4]}".rstrip())
    for failure in table.failures:
        click.echo(f"skipped {failure.entry_point} from {failure.distribution}: {failure.error}", err=True)
