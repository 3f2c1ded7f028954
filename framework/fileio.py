"""Files written whole or not at all, and JSON read with errors that name the file and line."""
from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from .errors import DatasetError, PosekitError

__all__ = ["atomic_write", "load_json", "file_mode", "cache_root"]


def cache_root() -> Path:
    """posekit's cache folder: ``$POSEKIT_CACHE``, else ``~/.cache/posekit`` (each user of it takes a subfolder)."""
    return Path(os.environ.get("POSEKIT_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "posekit"))


def file_mode() -> int:
    """The mode a new file gets from this process's umask (0o666 & ~umask), as ``open`` would give it."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(path: str | os.PathLike[str], content: str | bytes | Callable[[IO[Any]], None], *,
                 binary: bool | None = None) -> Path:
    """Write ``path`` whole or not at all: a temporary file in the same folder, then ``os.replace``.

    A reader sees the old file or the new one, never a torn one; a crash leaves
    at most a hidden ``.NAME.*.tmp`` file. The file gets the mode the umask gives
    new files (``mkstemp``'s 0600 would hide results from other users).

    Args:
        path: the file to write; its folder is created.
        content: text, bytes, or a function that writes to the open file.
        binary: open the file in binary mode; None: binary for bytes content, text otherwise.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if binary is None:
        binary = isinstance(content, bytes)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())
        with (os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8", newline="\n")) as fh:
            if callable(content):
                content(fh)
            else:
                fh.write(content)
            fh.flush()
            os.fsync(fh.fileno())  # the data is on disk before the name points at it
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_json(path: str | os.PathLike[str], what: str = "file", error: type[PosekitError] = DatasetError) -> Any:
    """Parse a JSON file; a missing, unreadable or malformed file raises ``error`` naming it (and the line).

    Args:
        path: the file.
        what: what the file is, for the message ("detections file", "meta.json").
        error: the exception class raised.
    """
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except json.JSONDecodeError as exc:
        raise error(f"{path}, line {exc.lineno}, column {exc.colno}: malformed JSON: {exc.msg}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read: {exc}") from None
