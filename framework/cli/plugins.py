"""``posekit plugins``: list the registered plugins (without importing them)."""
from __future__ import annotations

import click

from ..hookspecs import PLUGIN_KINDS


@click.command("plugins")
@click.option("--kind", type=click.Choice(PLUGIN_KINDS), help="Only plugins of this kind.")
@click.option("--params", "show_params", is_flag=True, help="Also print each plugin's default parameters.")
def command(kind: str | None, show_params: bool) -> None:
    """List plugins: kind, name, distribution, summary."""
    from ..manager import plugin_table

    table = plugin_table()
    records = table.list(kind)
    rows = [("KIND", "NAME", "DISTRIBUTION", "SUMMARY")]
    rows += [(r.kind, r.name, r.distribution, r.summary) for r in records]
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    for row in rows:
        click.echo("  ".join(cell.ljust(w) for cell, w in zip(row[:3], widths)) + "  " + row[3])
        rec = next((r for r in records if (r.kind, r.name) == row[:2]), None)
        if show_params and rec is not None and rec.defaults:
            params = ", ".join(f"{k}={v!r}" for k, v in rec.defaults.items())
            click.echo(" " * (widths[0] + 2) + f"params: {params}")
    for failure in table.failures:
        click.echo(f"skipped {failure.entry_point} from {failure.distribution}: {failure.error}", err=True)
