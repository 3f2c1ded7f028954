"""Geometry shared by the dataset writer, the symmetry finder and the tests."""
from __future__ import annotations

import numpy as np

__all__ = ["closed", "enclosed_volume", "inconsistent_faces", "likely_unit", "mesh_diameter"]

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


def _directed_edges(vertices: np.ndarray, faces: np.ndarray, rel: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Each face's three edges as (a, b) ids of vertices merged where their positions agree to ``rel`` of the
    mesh's size (texture seams split vertices), face by face: (3M,) a, (3M,) b, and the merged vertex count."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    scale = max(float(np.ptp(v, axis=0).max()), 1e-12)
    _, ids = np.unique(np.round(v / (scale * rel)).astype(np.int64), axis=0, return_inverse=True)
    g = ids.reshape(-1)[f]
    return np.concatenate([g[:, 0], g[:, 1], g[:, 2]]), np.concatenate([g[:, 1], g[:, 2], g[:, 0]]), int(g.max()) + 1


def closed(vertices: np.ndarray, faces: np.ndarray, rel: float = 1e-6) -> bool:
    """Whether a mesh's faces bound solids, wound consistently (either way).

    Vertices are one where their positions agree to ``rel`` of the mesh's size (seams
    of texture charts split them); then every directed edge must occur exactly once
    and its reverse too (each edge joins two faces of opposite winding), and no face may
    be degenerate.
    """
    if len(faces) == 0 or len(vertices) == 0:
        return False
    a, b, n = _directed_edges(vertices, faces, rel)
    if (a == b).any():
        return False
    forward = np.sort(a * n + b)
    if (forward[1:] == forward[:-1]).any():
        return False
    backward = b * n + a
    at = np.minimum(np.searchsorted(forward, backward), len(forward) - 1)
    return bool((forward[at] == backward).all())


def inconsistent_faces(vertices: np.ndarray, faces: np.ndarray, rel: float = 1e-6) -> int:
    """How many faces share a directed edge with another face: two neighbours wound opposite ways
    (0 for a consistently wound mesh, open or closed)."""
    if len(faces) == 0 or len(vertices) == 0:
        return 0
    a, b, n = _directed_edges(vertices, faces, rel)
    key = a * n + b
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    shared = (counts[inverse] > 1).reshape(3, -1).any(axis=0)
    return int(shared.sum())


def enclosed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The signed volume a mesh's faces enclose (cubic units of the vertices): positive when they are wound
    counter-clockwise seen from outside, negative inside out; for an open mesh it depends on its holes."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return 0.0
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)
