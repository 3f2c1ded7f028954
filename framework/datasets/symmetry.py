"""Symmetry transforms from BOP's models_info.json entries."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["rotation_about_axis", "symmetry_transforms", "symmetry_spec"]

#: BOP's discretisation step of continuous symmetries for evaluation (radians).
BOP_EVAL_STEP = 0.01


def rotation_about_axis(angles: np.ndarray, axis: Sequence[float]) -> np.ndarray:
    """(K, 3, 3) rotations by ``angles`` (radians) about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    angles = np.atleast_1d(np.asarray(angles, dtype=np.float64))
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def symmetry_transforms(info: Mapping[str, Any], step: float = BOP_EVAL_STEP) -> np.ndarray:
    """(K, 4, 4) symmetry transforms of one object, identity first.

    Discrete symmetries are the 4x4 row-major matrices of ``symmetries_discrete``
    (translation in mm). Each continuous symmetry ``{"axis", "offset"}`` is
    discretised as BOP does: ``n = ceil(pi / step)`` rotations by multiples of
    ``2 pi / n`` about the axis through ``offset``, composed with every discrete
    symmetry. Unlike bop_toolkit, the zero rotation is kept, so that the GT pose
    itself has error exactly 0.
    """
    disc = [np.eye(4)]
    for values in info.get("symmetries_discrete", []) or []:
        m = np.asarray(values, dtype=np.float64).reshape(4, 4)
        if np.abs(m - np.eye(4)).max() > 1e-9:
            disc.append(m)
    disc_arr = np.stack(disc)
    for sym in info.get("symmetries_continuous", []) or []:
        count = int(math.ceil(math.pi / step))
        R = rotation_about_axis(np.arange(count) * (2 * math.pi / count), sym["axis"])
        offset = np.asarray(sym.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64)
        cont = np.tile(np.eye(4), (count, 1, 1))
        cont[:, :3, :3] = R
        cont[:, :3, 3] = offset - R @ offset
        disc_arr = (cont[:, None] @ disc_arr[None]).reshape(-1, 4, 4)
    return disc_arr


def symmetry_spec(discrete: np.ndarray | None = None, axes: Sequence[Sequence[float]] = ()) -> dict[str, Any]:
    """A models_info-style entry: ``symmetries_discrete`` (flattened 4x4) and ``symmetries_continuous``."""
    out: dict[str, Any] = {}
    if discrete is not None and len(discrete):
        out["symmetries_discrete"] = [np.asarray(m, dtype=float).reshape(16).round(9).tolist() for m in discrete]
    if axes:
        out["symmetries_continuous"] = [{"axis": list(map(float, a)), "offset": [0.0, 0.0, 0.0]} for a in axes]
    return out
