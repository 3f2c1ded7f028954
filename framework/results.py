"""BOP results files: one CSV line per pose estimate.

The format is the BOP Challenge's (2019 and later)::

    scene_id,im_id,obj_id,score,R,t,time
    48,1,1,0.95,0.98 -0.17 0.01 0.17 0.98 -0.01 -0.01 0.01 0.99,-21.3 8.7 702.5,0.63

``R`` is the rotation's 9 values row-major and ``t`` the translation in mm,
each space separated; ``time`` is the time the method took for the *whole
image*, in seconds, and so the same on every line of one image (-1 when
unknown). The file is named ``{method}_{dataset}-{split}.csv`` with no ``_``
in the method name (the BOP evaluation splits the name at ``_``).
"""
from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ResultsError
from .fileio import atomic_write
from .types import ROTATION_TOLERANCE, Pose, PoseHypothesis

__all__ = [
    "HEADER",
    "TIME_TOLERANCE",
    "ResultRow",
    "format_row",
    "parse_results_filename",
    "parse_row",
    "read_results",
    "results_filename",
    "write_results",
]

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
#: Seconds by which two lines of one image may disagree on ``time`` (bop_toolkit's check).
TIME_TOLERANCE = 1e-3


@dataclass(frozen=True, eq=False)
class ResultRow:
    """One pose estimate of a results file.

    Attributes:
        scene_id, im_id: the image.
        obj_id: the object.
        score: confidence; the evaluation ranks estimates of an image by it.
        R: (3, 3) float64 rotation, object to camera.
        t: (3,) float64 translation in mm.
        time: seconds the method took for the whole image, -1 when unknown.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0

    def __post_init__(self) -> None:
        R = np.array(self.R, dtype=np.float64).reshape(3, 3)
        t = np.array(self.t, dtype=np.float64).reshape(3)
        R.flags.writeable = False
        t.flags.writeable = False
        for key in ("scene_id", "im_id", "obj_id"):
            object.__setattr__(self, key, int(getattr(self, key)))
        object.__setattr__(self, "score", float(self.score))
        object.__setattr__(self, "time", float(self.time))
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ResultRow):
            return NotImplemented
        return (
            (self.scene_id, self.im_id, self.obj_id, self.score, self.time)
            == (other.scene_id, other.im_id, other.obj_id, other.score, other.time)
            and np.array_equal(self.R, other.R)
            and np.array_equal(self.t, other.t)
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def key(self) -> tuple[int, int]:
        """(scene_id, im_id) of the image."""
        return (self.scene_id, self.im_id)

    @property
    def pose(self) -> Pose:
        return Pose(self.R, self.t)

    @classmethod
    def from_hypothesis(cls, scene_id: int, im_id: int, hyp: PoseHypothesis, time: float = -1.0) -> ResultRow:
        """The row of one :class:`PoseHypothesis` of image (scene_id, im_id)."""
        return cls(scene_id, im_id, hyp.obj_id, hyp.score, hyp.pose.R, hyp.pose.t, time)


def _num(value: float) -> str:
    """Shortest text that reads back to the same float64 (``repr``), ints without ``.0``."""
    value = float(value)
    if value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(value)


def format_row(row: ResultRow) -> str:
    """One CSV line (no newline): R row-major and t space separated, floats exact."""
    R = " ".join(_num(v) for v in row.R.ravel())
    t = " ".join(_num(v) for v in row.t)
    return f"{row.scene_id},{row.im_id},{row.obj_id},{_num(row.score)},{R},{t},{_num(row.time)}"


def write_results(path: str | os.PathLike[str], rows: Iterable[ResultRow]) -> None:
    """Write a results CSV with its header, atomically (:func:`posekit.fileio.atomic_write`)."""
    atomic_write(path, "".join([HEADER + "\n"] + [format_row(row) + "\n" for row in rows]))


def _floats(text: str, count: int, what: str) -> np.ndarray:
    parts = text.split()
    if len(parts) != count:
        raise ValueError(f"{what} needs {count} space-separated numbers, got {len(parts)}")
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{what} has a value that is not a number: {text.strip()!r}") from None
    if not np.isfinite(vals).all():
        raise ValueError(f"{what} must be finite, got {text.strip()!r}")
    return vals


def _int(text: str, what: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise ValueError(f"{what} must be an integer, got {text.strip()!r}") from None


def parse_row(line: str) -> ResultRow:
    """Parse and validate one CSV line; ValueError says what is wrong with it."""
    cells = line.rstrip("\r\n").split(",")
    if len(cells) != 7:
        raise ValueError(f"expected 7 comma-separated fields ({HEADER}), got {len(cells)}")
    scene_id, im_id, obj_id = (_int(c, n) for c, n in zip(cells[:3], ("scene_id", "im_id", "obj_id")))
    try:
        score, time = float(cells[3]), float(cells[6])
    except ValueError:
        raise ValueError(f"score and time must be numbers, got {cells[3].strip()!r} and {cells[6].strip()!r}") from None
    if not (math.isfinite(score) and math.isfinite(time)):
        raise ValueError(f"score and time must be finite, got {score} and {time}")
    if time < 0 and time != -1:
        raise ValueError(f"time must be seconds >= 0 or -1 (unknown), got {time}")
    R = _floats(cells[4], 9, "R").reshape(3, 3)
    t = _floats(cells[5], 3, "t")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > ROTATION_TOLERANCE or det <= 0:
        raise ValueError(f"R is not a rotation (|R^T R - I| = {err:.2g}, det = {det:.3g})")
    return ResultRow(scene_id, im_id, obj_id, score, R, t, time)


def read_results(path: str | os.PathLike[str]) -> list[ResultRow]:
    """Read and validate a results CSV.

    The header line is optional (as in bop_toolkit); blank lines are skipped.
    Every row must have an orthonormal R (to 1e-2, det +1), finite t and score,
    and the rows of one image must agree on ``time`` (to 1 ms).

    Raises:
        ResultsError: naming the file and line of the first problem.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ResultsError(f"{path}: results file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultsError(f"{path}: cannot read: {exc}") from None
    rows: list[ResultRow] = []
    first_line: dict[tuple[int, int], tuple[int, float]] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or (lineno == 1 and line.strip().replace(" ", "") == HEADER):
            continue
        try:
            row = parse_row(line)
        except ValueError as exc:
            raise ResultsError(f"{path}, line {lineno}: {exc}") from None
        seen = first_line.setdefault(row.key, (lineno, row.time))
        if abs(seen[1] - row.time) > TIME_TOLERANCE:
            raise ResultsError(
                f"{path}, line {lineno}: time {row.time} differs from {seen[1]} on line {seen[0]} "
                f"for the same image (scene {row.scene_id}, image {row.im_id}); time is per image"
            )
        rows.append(row)
    return rows


def results_filename(method: str, dataset: str, split: str) -> str:
    """``{method}_{dataset}-{split}.csv``, the name the BOP evaluation expects.

    Raises:
        ResultsError: if ``method`` contains ``_`` (or is empty), or a part contains a path separator.
    """
    if not method or "_" in method:
        hint = method.replace("_", "-") or "mymethod"
        raise ResultsError(f"method name {method!r} must be non-empty and contain no '_' (e.g. {hint!r})")
    for what, value in (("method", method), ("dataset", dataset), ("split", split)):
        if not value or "/" in value or os.sep in value:
            raise ResultsError(f"{what} {value!r} must be a non-empty name without path separators")
    return f"{method}_{dataset}-{split}.csv"


def parse_results_filename(name: str | os.PathLike[str]) -> tuple[str, str, str]:
    """(method, dataset, split) of a ``{method}_{dataset}-{split}.csv`` name.

    The split keeps any type suffix (``test-primesense`` gives split ``test-primesense``).
    """
    stem = Path(name).stem
    method, sep, rest = stem.partition("_")
    dataset, sep2, split = rest.partition("-")
    if not (sep and sep2 and method and dataset and split):
        raise ResultsError(f"{name}: results file name must be METHOD_DATASET-SPLIT.csv")
    return method, dataset, split
