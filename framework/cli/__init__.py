"""The ``posekit`` command line.

Each sub-command lives in its own module of this package and exports
``command`` (a click command); the module name with ``_`` -> ``-`` is the
command name. Modules import only when their command runs, so ``posekit
plugins`` never imports torch.
"""
from __future__ import annotations

import importlib
import pkgutil
import sys
import warnings

import click

from .. import __version__
from ..errors import PosekitError


def _command_modules() -> dict[str, str]:
    names = {}
    for info in pkgutil.iter_modules(__path__):
        if not info.name.startswith("_"):
            names[info.name.replace("_", "-")] = f"{__name__}.{info.name}"
    return names


class LazyGroup(click.Group):
    """A group whose commands are the modules of this package, imported on demand."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(_command_modules())

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        module = _command_modules().get(cmd_name)
        if module is None:
            return None
        return importlib.import_module(module).command


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="posekit")
def cli() -> None:
    """posekit: 6DoF pose estimation with a detector and point-pair-feature voting."""


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors print one line and exit 2, without a traceback."""
    warnings.filterwarnings("default", category=RuntimeWarning, module="posekit")
    try:
        cli.main(args=argv, prog_name="posekit", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except PosekitError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
