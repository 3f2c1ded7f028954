"""Geometry shared by the dataset writer, the symmetry finder and the tests."""
from __future__ import annotations

import numpy as np

__all__ = ["likely_unit", "mesh_diameter"]

#: Millimetres per unit, for :func:`likely_unit`.
_MM_PER_UNIT = ((1000.0, "metres"), (100.0, "decimetres"), (25.4, "inches"), (10.0, "centimetres"))


def likely_unit(too_small: float) -> tuple[float, str] | None:
    """(millimetres per unit, unit name) when lengths ``too_small`` times smaller than millimetres look like
    that unit (within 25 %), else None: 1000 -> (1000.0, "metres")."""
    for factor, unit in _MM_PER_UNIT:
        if 0.8 < too_small / factor < 1.25:
            return factor, unit
    return None


def mesh_diameter(vertices: np.ndarray, chunk: int = 2048) -> float:
    """Largest distance between two vertices, in the vertices' unit (BOP: mm).

    Exact: the farthest pair lies on the convex hull, so only its vertices are
    compared, in chunks of ``chunk`` rows (memory stays at chunk x hull size).
    Flat or degenerate vertex sets, which have no 3D hull, are compared whole.

    Args:
        vertices: (N, 3) points, N >= 1.
    """
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        raise ValueError("mesh_diameter: no vertices")
    try:
        v = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):
        pass
    best = 0.0
    for start in range(0, len(v), chunk):
        d2 = ((v[start:start + chunk, None, :] - v[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))
