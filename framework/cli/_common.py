"""posekit's one CLI vocabulary: the options, types and helpers every command uses.

Every command takes its shared options from here, never its own copy, so that
one spelling, one type and one help text hold everywhere:

* ``--dataset DIR`` (:func:`dataset_option`), ``--split NAME`` (:func:`split_option`),
  ``--limit N`` (:func:`limit_option`, an integer >= 1), ``--seed N`` (:func:`seed_option`),
  ``--quiet`` (:func:`quiet_option`).
* ``--out FILE`` is always a file (:func:`out_option`); a folder is ``--out-dir DIR``
  (:func:`out_dir_option`). :func:`check_out_file` / :func:`check_out_dir` check, before
  any work starts, that the path can be written, and :func:`removing_new_dirs` removes
  the folders a failed command created.
* ``--param KIND.KEY=VALUE`` (:func:`param_option`, :func:`parse_params`): values stay
  strings until the plugin is built against its typed declaration (:mod:`posekit.params`).
* ``--device`` (:func:`device_option`, :class:`DeviceType`): cpu, cuda or cuda:N; CUDA
  without a GPU is the one-line error "no CUDA device; use --device cpu".
* ``--store DIR`` (:func:`store_option`), ``--registry FILE`` (:func:`registry_option`,
  :func:`registry_path`).
* :func:`posekit_command`: a click command whose defaults are shown in one style and whose
  help ends with an ``Examples:`` block and the environment variables it reads.
* :func:`show_progress` / :func:`progress`: progress bars only on a terminal.
* Exit codes (:data:`EXIT_OK` ... :data:`EXIT_INTERRUPTED`); :func:`exit_for_skipped`.

A command module looks like::

    @posekit_command("detect", examples=["posekit detect --dataset data/lmo-like --detector oracle --out d.json"],
                     env=["POSEKIT_STORE"])
    @dataset_option()
    @split_option()
    @out_option(required=True, help="Detections JSON to write (BOP default-detections format).")
    @param_option(kinds=("detector",))
    @device_option()
    @limit_option()
    @quiet_option()
    def command(dataset, split, out, params, device, limit, quiet): ...
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import click

from ..errors import PosekitError

__all__ = [
    "ENVIRONMENT",
    "EXIT_BAD_INPUT",
    "EXIT_INTERNAL",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_SKIPPED",
    "PLUGIN_KINDS",
    "DeviceType",
    "build_pipeline",
    "check_out_dir",
    "check_out_file",
    "choose_pipeline",
    "combination_options",
    "dataset_option",
    "device_option",
    "executor_options",
    "exit_for_skipped",
    "help_epilog",
    "limit_option",
    "out_dir_option",
    "out_option",
    "param_option",
    "parse_params",
    "posekit_command",
    "progress",
    "quiet_option",
    "registry_option",
    "registry_path",
    "removing_new_dirs",
    "seed_option",
    "show_progress",
    "split_option",
    "store_option",
]

# -- exit codes ------------------------------------------------------------------
#: Success.
EXIT_OK = 0
#: An internal error (a bug in posekit or a plugin): one line, POSEKIT_TRACEBACK=1 shows the traceback.
EXIT_INTERNAL = 1
#: Bad input or usage: a bad option value, file, parameter, path (click's own code for usage errors).
EXIT_BAD_INPUT = 2
#: The command finished, but some images were skipped (the summary says which and why).
EXIT_SKIPPED = 3
#: Interrupted (Ctrl-C).
EXIT_INTERRUPTED = 130

#: The environment variables posekit reads, and what for (named in each command's help).
ENVIRONMENT: dict[str, str] = {
    "POSEKIT_REGISTRY": "registry.toml to read when --registry is not given (default ./registry.toml)",
    "POSEKIT_STORE": "model store folder when --store is not given (default ~/.cache/posekit/models)",
    "POSEKIT_CACHE": "cache of PPF model tables (default ~/.cache/posekit)",
    "POSEKIT_DISABLE_PLUGIN_AUTOLOAD": "set to 1: load no third-party plugins (entry points)",
    "POSEKIT_TRACEBACK": "set to 1: show the traceback of an internal error",
}

PLUGIN_KINDS = ("detector", "pose", "verifier")


# -- commands and help -------------------------------------------------------------
def help_epilog(examples: Sequence[str], env: Sequence[str] = ()) -> str:
    """The end of a command's help: an ``Examples:`` block, then the environment variables it reads.

    Args:
        examples: command lines, one per entry (``# comment`` at the end allowed).
        env: names from :data:`ENVIRONMENT`.
    """
    unknown = [name for name in env if name not in ENVIRONMENT]
    if unknown:
        raise ValueError(f"undocumented environment variables: {unknown}")
    parts = ["\b\nExamples:\n" + "\n".join(f"  {line}" for line in examples)]
    if env:
        width = max(len(name) for name in env)
        parts.append("\b\nEnvironment:\n" + "\n".join(f"  {name.ljust(width)}  {ENVIRONMENT[name]}" for name in env))
    return "\n\n".join(parts)


def posekit_command(name: str, *, examples: Sequence[str], env: Sequence[str] = (), **kwargs: Any):
    """``click.command(name)`` with posekit's conventions.

    Defaults are shown by click (``show_default``) for every option, and the help
    ends with :func:`help_epilog`'s ``Examples:`` block and environment variables.
    Keyword arguments go to ``click.command``.
    """
    if not examples:
        raise ValueError(f"command {name!r}: give at least one example")
    settings = {"show_default": True, **kwargs.pop("context_settings", {})}
    return click.command(name, epilog=help_epilog(examples, env), context_settings=settings, **kwargs)


def _option(*decls: str, **attrs: Any) -> Callable:
    if attrs.get("required") and "default" in attrs and attrs["default"] is None:
        # click 8.3+ takes an explicit default=None as a value: the option would no longer be required
        del attrs["default"]
    return click.option(*decls, **attrs)


def dataset_option(*, multiple: bool = False, required: bool = True, help: str | None = None) -> Callable:
    """``--dataset DIR``: a BOP dataset folder (``multiple``: repeatable, a tuple of Paths)."""
    text = help or ("BOP dataset folder (models/, split folders, test_targets_bop19.json)"
                    + ("; repeatable." if multiple else "."))
    return _option("--dataset", "dataset", multiple=multiple, required=required, metavar="DIR",
                   type=click.Path(exists=True, file_okay=False, path_type=Path), help=text)


def split_option(default: str = "test", help: str | None = None) -> Callable:
    """``--split NAME``: a split folder of the dataset."""
    return _option("--split", "split", default=default, metavar="NAME", show_default=True,
                   help=help or "Split folder of the dataset (test, val, train_pbr, ...).")


def limit_option(help: str | None = None) -> Callable:
    """``--limit N``: an integer >= 1; None means all."""
    return _option("--limit", "limit", type=click.IntRange(min=1), default=None, metavar="N", show_default="all",
                   help=help or "First N target images (file order), N >= 1.")


def seed_option(default: int | None = 0, help: str | None = None) -> Callable:
    """``--seed N``: the seed of whatever is random."""
    return _option("--seed", "seed", type=int, default=default, metavar="N",
                   help=help or "Random seed; the same seed gives the same result.")


def quiet_option() -> Callable:
    """``--quiet``: no progress bars (they are off anyway when stderr is not a terminal)."""
    return _option("--quiet", "quiet", is_flag=True,
                   help="No progress bars (they are also off when stderr is not a terminal).")


def out_option(*, help: str, required: bool = False, default: str | None = None, name: str = "out",
               show_default: bool | str = True) -> Callable:
    """``--out FILE``: always a file; ``help`` says which file and what is written to it."""
    return _option("--out", name, type=click.Path(dir_okay=False, path_type=Path), default=default,
                   required=required, metavar="FILE", help=help, show_default=show_default)


def out_dir_option(*, help: str, required: bool = False, default: str | None = None,
                   name: str = "out_dir") -> Callable:
    """``--out-dir DIR``: always a folder; ``help`` says what is written there."""
    return _option("--out-dir", name, type=click.Path(file_okay=False, path_type=Path), default=default,
                   required=required, metavar="DIR", help=help)


def store_option(help: str | None = None) -> Callable:
    """``--store DIR``: the model store folder (None: $POSEKIT_STORE, else ~/.cache/posekit/models)."""
    return _option("--store", "store", type=click.Path(file_okay=False, path_type=Path), default=None,
                   metavar="DIR", show_default="$POSEKIT_STORE, else ~/.cache/posekit/models",
                   help=help or "Model store folder (trained detectors).")


def registry_option(help: str | None = None) -> Callable:
    """``--registry FILE``: registry.toml (None: $POSEKIT_REGISTRY, else ./registry.toml)."""
    return _option("--registry", "registry", type=click.Path(dir_okay=False, path_type=Path), default=None,
                   metavar="FILE", show_default="$POSEKIT_REGISTRY, else ./registry.toml",
                   help=help or "registry.toml to read; a file named here or by $POSEKIT_REGISTRY must exist.")


def registry_path(value: str | os.PathLike[str] | None) -> Path:
    """--registry, else $POSEKIT_REGISTRY, else ./registry.toml."""
    return Path(value or os.environ.get("POSEKIT_REGISTRY") or "registry.toml")


def registry_named(value: str | os.PathLike[str] | None) -> bool:
    """Whether the registry was named (--registry or $POSEKIT_REGISTRY), so that it must exist."""
    return bool(value or os.environ.get("POSEKIT_REGISTRY"))


def param_option(kinds: Sequence[str] = PLUGIN_KINDS, *, name: str = "params", flag: str = "--param",
                 help: str | None = None) -> Callable:
    """``--param KIND.KEY=VALUE`` (repeatable): plugin parameters, parsed by :func:`parse_params`."""
    example = {"pose": "pose.icp=false", "detector": "detector.score_threshold=0.3",
               "verifier": "verifier.detector=orb"}.get("pose" if "pose" in kinds else kinds[0], "KIND.KEY=VALUE")
    text = help or (f"Plugin parameter, KIND one of {', '.join(kinds)}, e.g. {example} (repeatable); "
                    "`posekit plugins --params` lists each plugin's parameters, types and ranges.")
    return _option(flag, name, multiple=True, metavar="KIND.KEY=VALUE", help=text)


def parse_params(values: Iterable[str], kinds: Sequence[str] = PLUGIN_KINDS,
                 flag: str = "--param") -> dict[str, dict[str, Any]]:
    """``KIND.KEY=VALUE`` options -> {kind: {key: "VALUE"}}, one dict per kind in ``kinds``.

    Values stay strings here: each is parsed against the plugin's typed declaration
    (:mod:`posekit.params`) when the plugin is built, before any work starts.

    Raises:
        PosekitError: an item without ``=`` or ``.``, an empty key, or a kind outside ``kinds``.
    """
    out: dict[str, dict[str, Any]] = {kind: {} for kind in kinds}
    for item in values:
        name, sep, raw = item.partition("=")
        kind, dot, key = name.strip().partition(".")
        if not sep or not dot or kind not in out or not key.strip():
            raise PosekitError(f"{flag} {item!r}: expected KIND.KEY=VALUE with KIND one of {', '.join(kinds)}")
        out[kind][key.strip()] = raw
    return out


# -- devices ------------------------------------------------------------------------
class DeviceType(click.ParamType):
    """A torch device: ``cpu``, ``cuda`` or ``cuda:N``; CUDA must be there when asked for.

    The syntax is checked by click (a usage error); a CUDA device this machine does
    not have is a :class:`~posekit.errors.PosekitError` ("no CUDA device; use --device
    cpu"). torch is imported only when CUDA is asked for.
    """

    name = "device"

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        return "[cpu|cuda|cuda:N]"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> str:
        text = str(value).strip().lower()
        head, colon, index = text.partition(":")
        if not ((head == "cpu" and not colon) or (head == "cuda" and (not colon or index.isdigit()))):
            self.fail(f"{value!r}: expected cpu, cuda or cuda:N", param, ctx)
        if head == "cuda":
            check_cuda(text)
        return text


def check_cuda(device: str) -> None:
    """Raise a one-line PosekitError when ``device`` (cuda or cuda:N) is not on this machine."""
    import torch

    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        raise PosekitError("no CUDA device; use --device cpu")
    _, _, index = device.partition(":")
    if index and int(index) >= count:
        raise PosekitError(f"no CUDA device {index} (this machine has {count}: cuda:0..cuda:{count - 1}); "
                           "use --device cuda:0 or --device cpu")


def device_option(default: str | None = "cpu", help: str | None = None,
                  show_default: bool | str = True) -> Callable:
    """``--device [cpu|cuda|cuda:N]`` (:class:`DeviceType`); ``show_default`` a text for a None default."""
    return _option("--device", "device", type=DeviceType(), default=default, show_default=show_default,
                   help=help or "Torch device of the stages that use one.")


# -- combinations -------------------------------------------------------------------------
def combination_options(f: Callable) -> Callable:
    """--registry, --detector, --pose, --verifier, --param, --device (for run, compare's hybrid)."""
    for opt in reversed([
        registry_option(),
        _option("--detector", default=None, metavar="NAME", show_default="registry.toml's",
                help="Detector plugin; `oracle` (ground-truth masks) is used only when named."),
        _option("--pose", default=None, metavar="NAME", show_default="registry.toml's, else ppf-masked",
                help="Pose estimator plugin."),
        _option("--verifier", default=None, metavar="NAME", show_default="registry.toml's, else none",
                help="Verifier plugin."),
        param_option(),
        device_option(default=None, show_default="each plugin's own, cpu",
                      help="Torch device of the plugins that take one."),
    ]):
        f = opt(f)
    return f


def executor_options(f: Callable) -> Callable:
    """--executor, --address, --workers."""
    for opt in reversed([
        _option("--executor", "executor_name", type=click.Choice(["local", "processes", "ray"]), default="local",
                help="Where images are processed: here; over --workers processes of this machine (one CPU "
                     "thread each); or spread over a Ray cluster (pip install 'posekit[ray]')."),
        _option("--address", default=None, metavar="HOST:PORT", show_default="start a local Ray",
                help="Ray cluster address (e.g. ray://head:10001 or auto)."),
        _option("--workers", type=click.IntRange(min=1), default=None, metavar="N",
                show_default="the machine's or the cluster's CPUs", help="Worker processes or Ray workers."),
    ]):
        f = opt(f)
    return f


def choose_pipeline(dataset_name: str, registry: str | os.PathLike[str] | None, detector: str | None,
                    pose: str | None, verifier: str | None, params: Iterable[str], device: str | None):
    """The pipeline of registry.toml's combination for the dataset with the command line's overrides,
    and one line saying which combination it is and where each part came from.

    Every plugin is built here, so that a bad parameter is an error before any work starts.

    Raises:
        PosekitError: a named registry that does not exist; no detector named anywhere (the
            ground-truth ``oracle`` is never a silent default); a --detector or detector
            parameters that the pose estimator would not use; any bad plugin or parameter.
    """
    from ..manager import get_record
    from ..pipeline import NoDetectorError, Pipeline
    from ..registry import Registry

    path = registry_path(registry)
    reg = Registry.load(path, required=registry_named(registry))
    combo = reg.combination_for(dataset_name).with_overrides(detector=detector, pose=pose, verifier=verifier)
    overrides = parse_params(params)
    if device is not None:
        for kind in PLUGIN_KINDS:
            name = combo.plugin(kind)
            if name and "device" in get_record(kind, name).defaults:
                overrides[kind].setdefault("device", device)
    try:
        pipeline = Pipeline(combo, overrides)
    except NoDetectorError:
        raise PosekitError(
            f"no detector for dataset {dataset_name!r}: {reg.source_of(dataset_name)}; choose one with "
            f"`posekit select --dataset DIR --registry {path}`, or name one with --detector NAME "
            "(`posekit plugins --kind detector`; --detector oracle runs on the ground-truth masks)") from None
    if pipeline.detector is None and detector is not None:
        raise PosekitError(f"--detector {detector} is not used: pose plugin {combo.pose!r} votes over the whole "
                           "scene without detections; leave --detector out, or use --pose ppf-masked")
    given = {"detector": detector, "pose": pose, "verifier": verifier}
    kinds = [k for k in PLUGIN_KINDS if k in pipeline.plugins]
    from_cli = [k for k in kinds if given[k] is not None]
    from_reg = [k for k in kinds if given[k] is None]
    own = reg.exists and (reg.entry(dataset_name) is not None or reg.has_defaults)
    where = reg.source_of(dataset_name) if own else f"posekit's defaults ({reg.source_of(dataset_name)})"
    parts = []
    if from_cli:
        parts.append(", ".join(from_cli) + " from the command line")
    if from_reg:
        parts.append(", ".join(from_reg) + f" from {where}")
    note = ""
    if pipeline.detector is None:
        note = f"; {combo.pose} votes over the whole scene, no detector"
    elif combo.detector == "oracle":
        note = "; oracle gives the ground-truth masks"
    return pipeline, f"combination: {pipeline.label} ({'; '.join(parts)}{note})"


def build_pipeline(dataset_name: str, registry: str | os.PathLike[str] | None, detector, pose, verifier, params,
                   device):
    """:func:`choose_pipeline`'s pipeline alone."""
    return choose_pipeline(dataset_name, registry, detector, pose, verifier, params, device)[0]


# -- output paths -------------------------------------------------------------------------
def _existing_ancestor(path: Path) -> Path:
    """The nearest folder above (or at) ``path`` that exists; a file on the way is an error."""
    for parent in [path, *path.parents]:
        if parent.exists() or parent.is_symlink():
            return parent
    return Path(".")


def _probe_writable(folder: Path) -> str | None:
    """None if a file can be created in ``folder``, else why not (works as root and on read-only mounts)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".posekit-probe-", dir=folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(tmp)
    return None


def check_out_file(path: str | os.PathLike[str], what: str = "output file") -> Path:
    """Check, before any work, that the file ``path`` can be written; returns it as a Path.

    Raises:
        PosekitError: ``path`` is a folder, a folder on its way is a file, or the
            nearest existing folder is not writable (permissions, read-only filesystem).
    """
    path = Path(path)
    if path.is_dir():
        raise PosekitError(f"cannot write {what} {path}: it is a folder (give a file name)")
    _check_parent(path, what)
    if path.exists() and not os.access(path, os.W_OK):
        raise PosekitError(f"cannot write {what} {path}: the file is not writable")
    return path


def check_out_dir(path: str | os.PathLike[str], what: str = "output folder") -> Path:
    """Check, before any work, that the folder ``path`` can be created or written in; returns it.

    Raises:
        PosekitError: ``path`` or a folder on its way is a file, or it cannot be written.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise PosekitError(f"cannot write {what} {path}: it is a file, not a folder")
    base = _existing_ancestor(path)
    if not base.is_dir():
        raise PosekitError(f"cannot write {what} {path}: {base} is a file, not a folder")
    why = _probe_writable(base)
    if why is not None:
        raise PosekitError(f"cannot write {what} {path}: {base}: {why}")
    return path


def _check_parent(path: Path, what: str) -> None:
    base = _existing_ancestor(path.parent)
    if not base.is_dir():
        raise PosekitError(f"cannot write {what} {path}: {base} is a file, not a folder")
    why = _probe_writable(base)
    if why is not None:
        raise PosekitError(f"cannot write {what} {path}: {base}: {why}")


def check_png_file(path: str | os.PathLike[str], option: str) -> Path:
    """:func:`check_out_file` for a picture, which must also be named ``*.png``; ``option`` names it in the error."""
    path = check_out_file(path, "picture")
    if path.suffix.lower() != ".png":
        raise PosekitError(f"{option} {path}: give a .png file name")
    return path


def write_png(path: str | os.PathLike[str], picture: Any) -> Path:
    """Write an (H, W, 3) uint8 RGB picture to ``path`` (checked with :func:`check_out_file` first) as PNG."""
    import cv2
    import numpy as np

    path = check_out_file(path, "picture")
    with removing_new_dirs(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        ok, data = cv2.imencode(".png", np.ascontiguousarray(picture[:, :, ::-1]))
        if not ok:
            raise PosekitError(f"{path}: cannot encode the picture as PNG")
        path.write_bytes(data.tobytes())
    return path


@contextlib.contextmanager
def removing_new_dirs(*paths: str | os.PathLike[str] | None) -> Iterator[None]:
    """On an error inside the block, remove the folders of ``paths`` it created that are still empty.

    ``paths`` are output files or folders; their missing parent folders (and a
    missing folder itself) are noted before the block runs.
    """
    created: list[Path] = []
    for p in paths:
        if p is None:
            continue
        p = Path(p)
        for folder in [p, *p.parents]:
            if folder.exists() or folder == Path("."):
                break
            created.append(folder)
    try:
        yield
    except BaseException:
        for folder in sorted(set(created), key=lambda f: len(f.parts), reverse=True):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only when empty: never removes what the command did write
        raise


# -- progress and exit codes ----------------------------------------------------------------
def show_progress(quiet: bool = False) -> bool:
    """Whether to draw progress bars: not ``--quiet``, and stderr is a terminal (no ``\\r`` in logs).

    When not, the bars that plugins draw without asking (tqdm's defaults) are turned
    off too, in this process and the workers it starts (``TQDM_DISABLE=1``).
    """
    try:
        show = not quiet and sys.stderr.isatty()
    except (AttributeError, ValueError):
        show = False
    if not show:
        os.environ["TQDM_DISABLE"] = "1"
    return show


def progress(iterable: Iterable | None = None, *, quiet: bool = False, **kwargs: Any):
    """A tqdm bar on stderr, disabled by ``quiet`` or when stderr is not a terminal."""
    from tqdm import tqdm

    return tqdm(iterable, disable=not show_progress(quiet), **kwargs)


def exit_for_skipped(n_skipped: int) -> None:
    """End the command with :data:`EXIT_SKIPPED` when images were skipped (after printing the summary)."""
    if n_skipped:
        raise click.exceptions.Exit(EXIT_SKIPPED)


def plural(n: int, word: str, plural_form: str | None = None) -> str:
    """``"1 image"``, ``"2 images"``."""
    return f"{n} {word if n == 1 else (plural_form or word + 's')}"
