"""The ``posekit`` command line.

Each sub-command lives in its own module of this package and exports
``command`` (a click command); the module name with ``_`` -> ``-`` is the
command name. Modules import only when their command runs, so ``posekit
plugins`` never imports torch.

Exit codes (:mod:`posekit.cli._common`): 0 success; 1 internal error; 2 bad
input or usage; 3 finished with skipped images; 130 interrupted. Every error
is one line on stderr, ``error: ...``, without a traceback (an internal error
shows one with ``POSEKIT_TRACEBACK=1``).
"""
from __future__ import annotations

import importlib
import os
import pkgutil
import sys
import warnings

import click

from .. import __version__
from ..errors import PosekitError
from ._common import ENVIRONMENT, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED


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

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """Each command with its whole first sentence (click would cut it at the terminal's width)."""
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.get_command(ctx, name)
            if cmd is not None and not cmd.hidden:
                rows.append((name, cmd.get_short_help_str(limit=10_000)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


_EPILOG = (
    "\b\nExamples:\n"
    "  posekit synth --profile lmo-like --quick --out-dir data/lmo-like\n"
    "  posekit run --dataset data/lmo-like --detector oracle --limit 2\n"
    "  posekit eval --dataset data/lmo-like --results results/oracle+ppf-masked_lmo-like-test.csv\n"
    "\n\b\nEnvironment:\n"
    + "\n".join(f"  {k.ljust(31)}  {v}" for k, v in ENVIRONMENT.items())
    + "\n\n\b\nExit codes:\n"
    "  0    success\n"
    "  1    internal error (a bug: please report it)\n"
    "  2    bad input or usage (the message says what and where)\n"
    "  3    finished, but some images were skipped (the summary says which and why)\n"
    "  130  interrupted (Ctrl-C)"
)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100},
             epilog=_EPILOG)
@click.version_option(__version__, prog_name="posekit")
def cli() -> None:
    """posekit: 6DoF pose estimation with a detector and point-pair-feature voting."""


def _usage_line(exc: click.UsageError) -> str:
    """A click usage error as one line, pointing at the command's help."""
    hint = f"; see '{exc.ctx.command_path} --help'" if exc.ctx is not None else ""
    return f"error: {exc.format_message().rstrip('.')}{hint}"


def main(argv: list[str] | None = None) -> None:
    """Entry point: errors print one line and exit with the documented code, without a traceback."""
    warnings.filterwarnings("default", category=RuntimeWarning, module="posekit")
    if not _is_terminal(sys.stderr):
        os.environ.setdefault("TQDM_DISABLE", "1")  # also the bars plugins draw themselves: no \r in logs
    try:
        # not standalone, click returns (not raises) the code of ctx.exit / click.exceptions.Exit
        code = cli.main(args=argv, prog_name="posekit", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.UsageError as exc:
        click.echo(_usage_line(exc), err=True)
        sys.exit(EXIT_BAD_INPUT)
    except click.ClickException as exc:
        click.echo(f"error: {exc.format_message()}", err=True)
        sys.exit(exc.exit_code)
    except (click.exceptions.Abort, KeyboardInterrupt):
        click.echo("interrupted", err=True)
        sys.exit(EXIT_INTERRUPTED)
    except PosekitError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    except OSError as exc:
        # the machine's refusal (permissions, a full or read-only disk): the file and the reason
        where = f"{exc.filename}: " if exc.filename else ""
        click.echo(f"error: {where}{exc.strerror or exc}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    except Exception as exc:
        if os.environ.get("POSEKIT_TRACEBACK") == "1":
            raise
        first = str(exc).splitlines()[0] if str(exc) else ""
        click.echo(f"error: internal error: {type(exc).__name__}: {first} "
                   "(POSEKIT_TRACEBACK=1 shows the traceback; please report it)", err=True)
        sys.exit(EXIT_INTERNAL)
    if isinstance(code, int) and not isinstance(code, bool):
        sys.exit(code)


def _is_terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
