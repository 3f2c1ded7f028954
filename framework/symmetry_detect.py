"""Geometric (shape-only) symmetries of a mesh, found from the mesh itself.

A rotation ``S`` about an axis through the surface centroid is a symmetry when
the surface maps onto itself: surface samples moved by ``S`` lie on the
surface, up to ``tolerance x diameter`` (a high quantile of the point-to-mesh
distances, so that a few samples on a tiny feature do not veto a symmetry).

Candidates, following the inertia of the surface (its exact second moments):

- each principal axis is tested for a continuous symmetry (several unrelated
  angles must all pass), else for k-fold symmetry, k = 2 .. ``max_order``;
- an axis whose perpendicular moments are equal (an axis of revolution or of
  order >= 3 must have that) leaves the in-plane axes undetermined, so the
  180-degree flips perpendicular to it are searched on a 1-degree grid and
  refined;
- an isotropic surface (all three moments equal: cube, octahedron) adds the
  directions of its face normals, vertices and edge midpoints as axes.

The rotations found generate a group (closed under composition, each element
verified); the result is in BOP's models_info form: ``symmetries_discrete`` as
flattened 4x4 matrices (mm), ``symmetries_continuous`` as ``{axis, offset}``.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .datasets.symmetry import rotation_about_axis, symmetry_transforms
from .geometry import mesh_diameter

__all__ = [
    "SymmetryResult",
    "SurfaceDistance",
    "find_symmetries",
    "surface_moments",
    "surface_samples",
    "mesh_diameter",
    "same_symmetries",
]

#: Angles (degrees) a continuous symmetry must pass: no k-fold symmetry, k <= 12, passes them all.
CONTINUOUS_TEST_DEG = (23.0, 71.0, 137.0)
#: Refined in-plane flip angles this close (0.05 degrees) to a multiple of 7.5 degrees snap to it.
SNAP_STEP = np.radians(7.5)


@dataclass(frozen=True)
class SymmetryResult:
    """Symmetries of one mesh.

    Attributes:
        discrete: (K, 4, 4) float64 non-identity transforms (mm); with a continuous
            axis, only those not about that axis (e.g. a cylinder's flip).
        continuous: ((axis (3,), offset (3,) mm), ...) axes of revolution.
        residuals: {description: residual in mm} of each accepted generator (diagnostics).
    """

    discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    continuous: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    residuals: dict[str, float] = field(default_factory=dict)

    @property
    def is_symmetric(self) -> bool:
        return len(self.discrete) > 0 or len(self.continuous) > 0

    def spec(self) -> dict[str, Any]:
        """The models_info entry: ``symmetries_discrete`` and/or ``symmetries_continuous`` (empty if none)."""
        out: dict[str, Any] = {}
        if len(self.discrete):
            out["symmetries_discrete"] = [_clean(m.reshape(16)) for m in self.discrete]
        if self.continuous:
            out["symmetries_continuous"] = [{"axis": _clean(a), "offset": _clean(o)} for a, o in self.continuous]
        return out

    def transforms(self, step: float) -> np.ndarray:
        """(K, 4, 4) all symmetry transforms, identity first; continuous ones every ~2 ``step`` radians."""
        return symmetry_transforms(self.spec(), step)

    def describe(self) -> str:
        """One line, e.g. ``continuous about [0, 0, 1] + 1 discrete``."""
        parts = [f"continuous about {_fmt(a)}" for a, _ in self.continuous]
        if len(self.discrete):
            parts.append(f"{len(self.discrete)} discrete")
        return " + ".join(parts) if parts else "none"


def _clean(values: np.ndarray, decimals: int = 6) -> list[float]:
    v = np.round(np.asarray(values, np.float64), decimals) + 0.0  # + 0.0 turns -0.0 into 0.0
    return v.tolist()


def _fmt(vec: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in _clean(vec, 4)) + "]"


# --------------------------------------------------------------------------- surface geometry
def _triangles(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]  # (M, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return tri, area


def surface_moments(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact centroid (3,) mm and (3, 3) covariance mm^2 of the mesh surface (uniform area density).

    Per triangle (a, b, c) with s = a + b + c: E[x] = s / 3 and
    E[x x^T] = (a a^T + b b^T + c c^T + s s^T) / 12.
    """
    tri, area = _triangles(vertices, faces)
    total = area.sum()
    if total <= 0:
        raise ValueError("mesh has no surface area")
    s = tri.sum(axis=1)
    centroid = (area[:, None] * s / 3.0).sum(0) / total
    second = np.einsum("mij,mik->mjk", tri, tri) + np.einsum("mj,mk->mjk", s, s)
    moment = (area[:, None, None] * second / 12.0).sum(0) / total
    return centroid, moment - np.outer(centroid, centroid)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniformly distributed over the mesh surface (area-weighted), mm."""
    tri, area = _triangles(vertices, faces)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1.0
    r1, r2 = np.where(flip, 1.0 - r1, r1), np.where(flip, 1.0 - r2, r2)
    t = tri[pick]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])


class SurfaceDistance:
    """Unsigned distance from points to a mesh surface (open3d's closest-point query)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from ._open3d import open3d

        self._o3d = open3d()
        self._scene = self._o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(self._o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                                  self._o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Distances (...) in mm of points (..., 3)."""
        pts = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        d = self._scene.compute_distance(self._o3d.core.Tensor(pts)).numpy()
        return d.reshape(np.shape(points)[:-1]).astype(np.float64)


# --------------------------------------------------------------------------- the search
@dataclass
class _Search:
    """What every test needs: samples, the distance query, centre, threshold (mm)."""

    samples: np.ndarray  # (N, 3)
    distance: SurfaceDistance
    centre: np.ndarray  # (3,)
    threshold: float  # mm
    quantile: float

    def residuals(self, R: np.ndarray, coarse: bool = False) -> np.ndarray:
        """(C,) quantile of point-to-surface distances (mm) of the samples rotated by (C, 3, 3) about the centre.

        ``coarse`` uses every fourth sample (for grid searches, verified after).
        """
        local = (self.samples[::4] if coarse else self.samples) - self.centre
        moved = np.einsum("cij,nj->cni", R, local) + self.centre
        return np.quantile(self.distance(moved), self.quantile, axis=1)

    def mean_residual(self, R: np.ndarray) -> float:
        moved = (self.samples - self.centre) @ R.T + self.centre
        return float(self.distance(moved).mean())


def _axis_symmetry(search: _Search, axis: np.ndarray, max_order: int) -> tuple[str, int, float]:
    """('continuous', 0, res), ('discrete', n, res) with n >= 2, or ('none', 1, res) for one axis."""
    cont = search.residuals(rotation_about_axis(np.radians(CONTINUOUS_TEST_DEG), axis))
    if cont.max() <= search.threshold:
        return "continuous", 0, float(cont.max())
    orders = np.arange(2, max_order + 1)
    res = search.residuals(rotation_about_axis(2 * np.pi / orders, axis))
    ok = np.flatnonzero(res <= search.threshold)
    if len(ok) == 0:
        return "none", 1, float(res.min())
    return "discrete", int(orders[ok[-1]]), float(res[ok[-1]])


def _perpendicular_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to ``axis``; the first from the most perpendicular x/y/z."""
    e = np.eye(3)[int(np.argmin(np.abs(axis)))]
    p = e - (e @ axis) * axis
    p /= np.linalg.norm(p)
    return p, np.cross(axis, p)


def _flip(u: np.ndarray) -> np.ndarray:
    """(3, 3) rotation by 180 degrees about the unit vector ``u``."""
    return 2.0 * np.outer(u, u) - np.eye(3)


def _flip_search(search: _Search, axis: np.ndarray, step_deg: float = 1.0) -> list[np.ndarray]:
    """180-degree flips about axes perpendicular to ``axis`` that pass: one per run of passing grid angles."""
    from scipy.optimize import minimize_scalar

    p, q = _perpendicular_basis(axis)
    phis = np.radians(np.arange(0.0, 180.0, step_deg))
    us = np.cos(phis)[:, None] * p + np.sin(phis)[:, None] * q
    res = search.residuals(2.0 * us[:, :, None] * us[:, None, :] - np.eye(3), coarse=True)
    ok = res <= search.threshold * 1.5
    if not ok.any():
        return []
    if ok.all():  # about an axis of revolution every in-plane flip passes: take the one about p
        return [_flip(p)]
    out = []
    # Runs of passing angles (cyclic: 180 degrees wraps onto 0); refine the best angle of each run.
    starts = np.flatnonzero(ok & ~np.roll(ok, 1))
    for s in starts:
        run = [s]
        while ok[(run[-1] + 1) % len(ok)] and len(run) < len(ok):
            run.append((run[-1] + 1) % len(ok))
        best = phis[run[int(np.argmin(res[run]))]]
        half = np.radians(step_deg)

        def cost(phi: float) -> float:
            return search.mean_residual(_flip(np.cos(phi) * p + np.sin(phi) * q))

        phi = minimize_scalar(cost, bounds=(best - half, best + half), method="bounded",
                              options={"xatol": 1e-6}).x
        snapped = round(phi / SNAP_STEP) * SNAP_STEP  # meshes built in a frame have their flips on round angles
        if abs(snapped - phi) < np.radians(0.05):
            phi = snapped
        R = _flip(np.cos(phi) * p + np.sin(phi) * q)
        if search.residuals(R[None])[0] <= search.threshold:
            out.append(R)
    return out


def _unique_directions(dirs: np.ndarray, weights: np.ndarray, limit: int, cos_tol: float = 0.9994) -> list[np.ndarray]:
    """Up to ``limit`` distinct directions (sign ignored), heaviest total weight first."""
    keep = np.linalg.norm(dirs, axis=1) > 1e-9
    dirs, weights = dirs[keep], weights[keep]
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    sign = np.sign(dirs[np.arange(len(dirs)), np.argmax(np.abs(dirs), axis=1)])
    dirs = dirs * sign[:, None]
    _, first, inv = np.unique(np.round(dirs, 2), axis=0, return_index=True, return_inverse=True)
    totals = np.bincount(inv.reshape(-1), weights=weights)
    out: list[np.ndarray] = []
    for group in np.argsort(-totals):
        d = dirs[first[group]]
        if all(abs(d @ o) < cos_tol for o in out):
            out.append(d)
        if len(out) >= limit:
            break
    return out


def _extra_axes(vertices: np.ndarray, faces: np.ndarray, centre: np.ndarray, limit: int = 40) -> list[np.ndarray]:
    """Axes of an isotropic surface: face normals, vertex and edge-midpoint directions from the centre."""
    tri, area = _triangles(vertices, faces)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    keep = area > 0
    v = np.asarray(vertices, np.float64) - centre
    f = np.asarray(faces, np.int64)
    mids = 0.5 * (v[f] + v[np.roll(f, 1, axis=1)]).reshape(-1, 3)
    axes = []
    for dirs, weights in ((normals[keep], area[keep]), (v, np.linalg.norm(v, axis=1)),
                          (mids, np.linalg.norm(mids, axis=1))):
        axes += _unique_directions(dirs, weights, limit // 3)
    return axes


def _closure(generators: Sequence[np.ndarray], cap: int = 240, tol: float = 2e-2) -> list[np.ndarray]:
    """The group (3x3 rotations) generated by ``generators``, identity first; at most ``cap`` elements."""
    group = [np.eye(3)]
    frontier = [np.eye(3)]
    while frontier and len(group) < cap:
        new = []
        for a in frontier:
            for g in generators:
                c = g @ a
                if all(np.abs(c - h).max() > tol for h in group):
                    group.append(c)
                    new.append(c)
        frontier = new
    return group


def _modulo_axis(elements: Sequence[np.ndarray], axis: np.ndarray) -> list[np.ndarray]:
    """Drop rotations about ``axis``; keep one element per class modulo rotations about it."""
    out: list[np.ndarray] = []
    for R in elements:
        if (R @ axis) @ axis > 1 - 1e-4:
            continue  # about the axis (or the identity): part of the continuous symmetry
        if any(((o.T @ R) @ axis) @ axis > 1 - 1e-4 for o in out):
            continue  # o^-1 R is about the axis: equivalent to o
        out.append(R)
    return out


def _principal_axes(cov: np.ndarray, degenerate_tol: float) -> tuple[np.ndarray, list[int], bool]:
    """Eigenvectors (columns), the indices of axes whose perpendicular moments are equal, isotropy."""
    lam, vec = np.linalg.eigh(cov)
    scale = max(float(lam.max()), 1e-12)
    close = lambda i, j: abs(lam[i] - lam[j]) <= degenerate_tol * scale  # noqa: E731
    unique_axes = [i for i in range(3) if close(*[j for j in range(3) if j != i])]
    isotropic = close(0, 1) and close(1, 2)
    return vec, unique_axes, isotropic


def find_symmetries(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    diameter: float | None = None,
    tolerance: float = 0.01,
    quantile: float = 0.99,
    n_samples: int = 2000,
    max_order: int = 12,
    degenerate_tol: float = 0.01,
    seed: int = 0,
) -> SymmetryResult:
    """Find the rotational symmetries of a mesh's shape (colour ignored).

    Args:
        vertices: (N, 3) positions in mm.
        faces: (M, 3) vertex indices.
        diameter: the object's diameter in mm (computed from the vertices if None).
        tolerance: accepted residual, as a fraction of the diameter.
        quantile: which quantile of the point-to-surface distances is the residual.
        n_samples: surface samples tested.
        max_order: the largest k tested for k-fold symmetry.
        degenerate_tol: relative difference under which two principal moments count as equal.
        seed: sampling seed (the result is deterministic).

    Returns:
        The symmetries, about axes through the surface centroid.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    diameter = float(diameter) if diameter else mesh_diameter(vertices)
    centre, cov = surface_moments(vertices, faces)
    search = _Search(surface_samples(vertices, faces, n_samples, seed), SurfaceDistance(vertices, faces),
                     centre, tolerance * diameter, quantile)
    vec, unique_axes, isotropic = _principal_axes(cov, degenerate_tol)
    axes = [vec[:, i] for i in range(3)]
    flip_axes = [vec[:, i] for i in unique_axes]
    if isotropic:
        axes += _extra_axes(vertices, faces, centre)
    generators: list[np.ndarray] = []
    continuous: list[np.ndarray] = []
    residuals: dict[str, float] = {}
    for axis in axes:
        axis = _canonical(axis)
        if any(abs(axis @ c) > 0.9994 for c in continuous):
            continue
        kind, order, res = _axis_symmetry(search, axis, max_order)
        if kind == "continuous":
            continuous.append(axis)
            residuals[f"continuous {_fmt(axis)}"] = res
        elif kind == "discrete":
            generators.append(rotation_about_axis(2 * np.pi / order, axis)[0])
            residuals[f"{order}-fold {_fmt(axis)}"] = res
        # An isotropic surface's flip axes are among its extra axes (through edges, faces, vertices).
        if kind != "none" and not isotropic and any(abs(axis @ f) > 0.9994 for f in flip_axes):
            generators += _flip_search(search, axis)
    group = _closure(generators)[1:] if generators else []
    if group:
        group = [R for R, r in zip(group, search.residuals(np.stack(group))) if r <= search.threshold]
    for axis in continuous:
        group = _modulo_axis(group, axis)
    discrete = np.stack([_about(R, centre) for R in group]) if group else np.zeros((0, 4, 4))
    # Any point of the axis is a valid offset: report the one nearest the model origin.
    return SymmetryResult(discrete, tuple((a, centre - (centre @ a) * a) for a in continuous), residuals)


def _canonical(axis: np.ndarray) -> np.ndarray:
    """Unit axis with its largest component positive."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return axis if axis[np.argmax(np.abs(axis))] > 0 else -axis


def _about(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(4, 4) rotation ``R`` about the point ``centre``: x -> R (x - c) + c."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre
    return T


def same_symmetries(a: dict[str, Any], b: dict[str, Any], diameter: float, step: float = np.radians(5.0),
                    tol: float = 0.01) -> bool:
    """Whether two models_info symmetry entries describe the same set of transforms.

    Both are discretised with the same ``step``; every transform of each must be
    within ``tol x diameter`` (on points at the diameter's scale) of one of the other's.
    """
    ta, tb = symmetry_transforms(a, step), symmetry_transforms(b, step)

    def covered(x: np.ndarray, y: np.ndarray) -> bool:
        dR = np.abs(x[:, None, :3, :3] - y[None, :, :3, :3]).max(axis=(2, 3)) * diameter / 2
        dt = np.abs(x[:, None, :3, 3] - y[None, :, :3, 3]).max(axis=2)
        return bool(((dR + dt) <= tol * diameter).any(axis=1).all())

    return covered(ta, tb) and covered(tb, ta)
