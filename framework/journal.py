"""The journal of a run: what produced it, which images are done, who is writing it.

A run writing the results file ``OUT`` keeps three files next to it:

* ``OUT.partial``, the journal. Its first line is the provenance header
  ``#posekit-run {json}`` (:func:`provenance`: posekit version, dataset folder
  and split, plugins, every parameter). Then each finished image's rows are
  appended in one write, followed by a line ``#done scene_id im_id``. A rerun
  keeps the complete blocks, drops a torn tail and goes on with the images not
  yet done. When the split is finished the journal becomes ``OUT`` in one
  atomic rename, rows in file order.
* ``OUT.run.json``, written with ``OUT``: the provenance and the last run's
  summary, so that a finished file still says what produced it.
* ``OUT.lock``, held (``flock``, advisory) while a run writes ``OUT``: a second
  run to the same ``OUT`` refuses instead of appending to the same journal.

A resume whose provenance differs from the journal's (or from ``OUT.run.json``
of a finished file) refuses, naming what differs: one file never mixes rows of
different settings.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from . import __version__
from .errors import PosekitError
from .fileio import atomic_write
from .results import ResultRow, format_row, parse_row, write_results

try:
    import fcntl
except ImportError:  # pragma: no cover - not on Windows: runs are then not locked
    fcntl = None  # type: ignore[assignment]

if TYPE_CHECKING:  # pragma: no cover
    from .datasets import BopDataset
    from .pipeline import Pipeline

__all__ = [
    "DONE_MARK",
    "HEADER_MARK",
    "ResultsJournal",
    "ResumeError",
    "RunLock",
    "provenance",
    "provenance_differences",
]

HEADER_MARK = "#posekit-run"
DONE_MARK = "#done"


class ResumeError(PosekitError):
    """An earlier run's output cannot be resumed with these settings, or another run is writing it."""


def _plain(value: Any) -> Any:
    """``value`` as JSON gives it back (tuples -> lists, other objects -> str), so that values compare."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def provenance(dataset: BopDataset, split: str, pipeline: Pipeline) -> dict[str, Any]:
    """What produces a run's rows: posekit version, dataset folder, split, plugins, every parameter."""
    combo = pipeline.combination
    return _plain({
        "posekit_version": __version__,
        "dataset": str(Path(dataset.root).resolve()),
        "split": split,
        "detector": combo.detector if pipeline.detector is not None else None,
        "pose": combo.pose,
        "verifier": combo.verifier,
        "params": pipeline.resolved_params(),
    })


def _flatten(value: Any, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    """Every leaf of ``value`` by its exact key path (a key "" and a key "params" stay apart); an empty
    mapping is a leaf of its own, so that a header without it differs from one with it."""
    if isinstance(value, Mapping) and value:
        out: dict[tuple[str, ...], Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, (*path, str(k))))
        return out
    return {path: value}


def _key_text(path: tuple[str, ...]) -> str:
    """A key path as the user writes it: parameters as KIND.KEY, the rest dotted; a key that is not a plain
    name (empty, or with dots, spaces or control characters, as a damaged file may hold) in JSON quotes,
    so that the message stays one line and says which key it is."""
    parts = path[1:] if len(path) > 1 and path[0] == "params" else path
    return ".".join(p if p.replace("-", "_").isidentifier() else json.dumps(p) for p in parts)


def provenance_differences(then: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    """What differs between two provenances, one ``key: then -> now`` text per key (parameters as KIND.KEY)."""
    a, b = _flatten(then), _flatten(now)
    out = []
    for key in sorted(set(a) | set(b), key=lambda k: (len(k) - (k[:1] == ("params",)), _key_text(k), k)):
        if a.get(key, "<unset>") != b.get(key, "<unset>"):
            out.append(f"{_key_text(key)}: {json.dumps(a.get(key, '<unset>'))} -> "
                       f"{json.dumps(b.get(key, '<unset>'))}")
    return out


class RunLock:
    """An exclusive advisory lock on ``path`` (``flock``), held by one run at a time.

    The lock file holds the holder's process id; it is removed on release. A
    run that opened the file just before the holder removed it checks, once it
    has the lock, that the file it locked is still the one at ``path``.
    """

    def __init__(self, path: str | os.PathLike[str], what: str) -> None:
        self.path = Path(path)
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock; ResumeError when another process holds it."""
        if fcntl is None:
            return
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _read_pid(fd)
                os.close(fd)
                by = f" by process {holder}" if holder else ""
                raise ResumeError(f"{self.what}: another posekit run is writing it (lock {self.path} held{by}); "
                                  "wait for it to finish, or give another --out") from None
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # the holder removed the file as we opened it: lock the new one
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)  # closing releases the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_pid(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", errors="replace").strip()
    except OSError:
        return ""
    return text if text.isdigit() else ""


def _done_key(line: str) -> tuple[int, int] | None:
    """(scene_id, im_id) of a ``#done SID IM`` line, None when it is malformed."""
    parts = line.split()
    if len(parts) != 3 or parts[0] != DONE_MARK or not (parts[1].isdigit() and parts[2].isdigit()):
        return None
    return int(parts[1]), int(parts[2])


def parse_header(line: str, path: Path) -> dict[str, Any]:
    """The provenance of a ``#posekit-run {json}`` line.

    Raises:
        ResumeError: naming ``path``, when the line is not such a header.
    """
    mark, _, text = line.strip().partition(" ")
    if mark != HEADER_MARK:
        raise ResumeError(f"{path}, line 1: not a posekit journal header (expected '{HEADER_MARK} {{...}}')")
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ResumeError(f"{path}, line 1: malformed journal header: {exc}") from None
    if not isinstance(value, dict):
        raise ResumeError(f"{path}, line 1: malformed journal header: expected a JSON object")
    return value


class ResultsJournal:
    """The journal of the results file ``out`` (``OUT.partial``), its run record and its lock."""

    def __init__(self, out: str | os.PathLike[str]) -> None:
        self.out = Path(out)
        self.path = self.out.with_name(self.out.name + ".partial")
        self.record_path = self.out.with_name(self.out.name + ".run.json")
        self.lock = RunLock(self.out.with_name(self.out.name + ".lock"), str(self.out))
        #: Images journalled by this process (so that a failed run can tidy a journal it started).
        self.appended = 0

    # -- what an earlier run left -----------------------------------------------------------
    def check_resumable(self, header: Mapping[str, Any]) -> None:
        """Refuse (ResumeError) when ``OUT`` or the journal was produced with another provenance.

        A finished ``OUT`` must have its ``OUT.run.json``; a journal with complete
        blocks must start with a header. Call with the lock held.
        """
        hint = "start over with --fresh, or give another --out"
        if self.out.exists():
            then = self.finished_provenance()
            if then is None:
                raise ResumeError(f"{self.out}: exists, and {self.record_path.name} that says what produced it "
                                  f"does not; {hint}")
            self._compare(then, header, self.out, hint)
        if self.path.exists():
            try:
                then = self._journal_header()
            except ResumeError as exc:
                raise ResumeError(f"{exc}; cannot tell what produced it: {hint}") from None
            if then is not None:
                self._compare(then, header, self.path, hint)

    def _compare(self, then: Mapping[str, Any], now: Mapping[str, Any], where: Path, hint: str) -> None:
        diffs = provenance_differences(then, now)
        if diffs:
            raise ResumeError(f"{where}: was produced with other settings ({'; '.join(diffs)}); resuming would mix "
                              f"them in one file: {hint}")

    def finished_provenance(self) -> dict[str, Any] | None:
        """The provenance in ``OUT.run.json``, None when there is none."""
        if not self.record_path.exists():
            return None
        try:
            record = json.loads(self.record_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ResumeError(f"{self.record_path}: cannot read the run record: {exc}; start over with --fresh"
                              ) from None
        prov = record.get("provenance") if isinstance(record, dict) else None
        if not isinstance(prov, dict):
            raise ResumeError(f"{self.record_path}: the run record has no 'provenance' object; start over with "
                              "--fresh")
        return prov

    def _journal_header(self) -> dict[str, Any] | None:
        """The journal's header; None for an empty journal or a torn first line (no block can follow it).

        Raises:
            ResumeError: the journal has content but no header (another program's, or an older posekit's).
        """
        with open(self.path, "rb") as fh:
            first = fh.readline()
        if not first.endswith(b"\n"):
            return None
        return parse_header(first.decode("utf-8", errors="replace"), self.path)

    def recover(self) -> tuple[list[ResultRow], set[tuple[int, int]]]:
        """Rows and image keys of the journal's complete blocks; a torn tail is cut off the file."""
        done: set[tuple[int, int]] = set()
        rows: list[ResultRow] = []
        if not self.path.exists():
            return rows, done
        data = self.path.read_bytes()
        good_end, block = 0, []
        pos = 0
        for lineno, raw in enumerate(data.splitlines(keepends=True)):
            pos += len(raw)
            if not raw.endswith(b"\n"):
                break  # torn last line
            line = raw.decode("utf-8", errors="replace").strip()
            if lineno == 0 and line.startswith(HEADER_MARK):
                good_end = pos
                continue
            if line.startswith(DONE_MARK):
                key = _done_key(line)
                if key is None:
                    break  # a damaged mark: redo from here
                done.add(key)
                rows += block
                block = []
                good_end = pos
            elif line:
                try:
                    block.append(parse_row(line))
                except (PosekitError, ValueError):
                    break  # a damaged block: redo it
        if good_end != len(data):
            with open(self.path, "r+b") as fh:
                fh.truncate(good_end)
        return rows, done

    # -- writing -----------------------------------------------------------------------------
    def discard(self) -> None:
        """Remove what an earlier run left (``--fresh``): the results file, its record, the journal."""
        for path in (self.out, self.record_path, self.path):
            path.unlink(missing_ok=True)

    def start(self, header: Mapping[str, Any]) -> None:
        """Begin the journal with ``header`` unless it has one already (a resume)."""
        if self.path.exists() and self.path.stat().st_size > 0:
            with open(self.path, "rb") as fh:
                if fh.readline().endswith(b"\n"):
                    return
        self._write(f"{HEADER_MARK} {json.dumps(dict(header), sort_keys=True)}\n", mode="w")

    def _write(self, text: str, mode: str = "a") -> None:
        with open(self.path, mode, encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())

    def append(self, key: tuple[int, int], rows: Sequence[ResultRow]) -> None:
        """Journal one finished image: its rows and its ``#done`` mark, in one write."""
        self._write("".join(format_row(r) + "\n" for r in rows) + f"{DONE_MARK} {key[0]} {key[1]}\n")
        self.appended += 1

    def has_blocks(self) -> bool:
        """Whether the journal holds any finished image."""
        if not self.path.exists():
            return False
        with open(self.path, "rb") as fh:
            return any(line.startswith(DONE_MARK.encode()) for line in fh)

    def abandon(self) -> None:
        """After a failed run: remove a journal that holds no finished image (only its header)."""
        if self.path.exists() and not self.has_blocks():
            self.path.unlink(missing_ok=True)

    def finish(self, rows: Iterable[ResultRow], header: Mapping[str, Any], summary: Mapping[str, Any]) -> None:
        """Write ``OUT`` (atomically) and ``OUT.run.json``, then remove the journal."""
        rows = list(rows)
        record = {"provenance": dict(header), "images_done": len({r.key for r in rows}), "rows": len(rows),
                  "last_run": dict(summary)}
        # the record first: a kill between the two leaves a journal to resume, never an OUT without its record
        _write_json_atomic(self.record_path, record)
        write_results(self.out, rows)
        self.path.unlink(missing_ok=True)


def _write_json_atomic(path: Path, value: Any) -> None:
    atomic_write(path, json.dumps(value, indent=2, sort_keys=True, default=str) + "\n")
