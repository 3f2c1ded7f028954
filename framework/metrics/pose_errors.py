"""The BOP 19 pose errors: MSSD, MSPD and VSD, vectorized.

Definitions (Hodan et al., BOP Challenge 2019+, as bop_toolkit's pose_error.py):

- MSSD (maximum symmetry-aware surface distance), in mm:
  ``min_S max_x || P_est x - P_gt S x ||`` over the model vertices x and the
  object's symmetry transforms S.
- MSPD (maximum symmetry-aware projection distance), in pixels: the same with
  ``proj(P x)`` for ``P x``.
- VSD (visible surface discrepancy), in [0, 1]: from the *distance* images
  (distance from the camera centre, not depth) of the model rendered at the
  estimated and the GT pose and of the test image, the visibility masks of
  both renders (bop19 mode), and a step cost with misalignment tolerance tau:
  ``(#{p in V_gt & V_est : |D_gt - D_est| >= tau} + #(V_gt ^ V_est)) / #(V_gt | V_est)``.

The matrix functions take E estimates and G ground-truth poses of one object
and return all E x G errors at once (VSD: one per tau).
"""
from __future__ import annotations

import numpy as np

from ..types import CameraIntrinsics

__all__ = [
    "mssd_matrix",
    "mspd_matrix",
    "vsd_errors",
    "distance_factor",
    "visibility_mask",
    "spheres_overlap",
]

#: Elements (points x poses) processed per chunk, to bound memory (~100 MB of float64).
CHUNK_ELEMENTS = 4_000_000
#: Vertices of the subset whose errors bound the full errors from below (pruning).
SUBSET_SIZE = 64


def _as_stack(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    if len(R) != len(t):
        raise ValueError(f"{len(R)} rotations but {len(t)} translations")
    return R, t


def _subset(points: np.ndarray) -> np.ndarray:
    """Indices of ~64 vertices: the extremes along 13 directions, then evenly spaced ones."""
    dirs = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1],
                     [0, 1, 1], [0, 1, -1], [1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1]], dtype=np.float64)
    proj = (points - points.mean(axis=0)) @ dirs.T
    idx = np.concatenate([proj.argmax(axis=0), proj.argmin(axis=0),
                          np.linspace(0, len(points) - 1, SUBSET_SIZE).astype(int)])
    return np.unique(idx)[: 2 * SUBSET_SIZE]


def _min_over_symmetries(evaluate, points: np.ndarray, n_pairs: int, n_syms: int, cap: float) -> np.ndarray:
    """min over symmetries k of ``evaluate(points, pair_idx, sym_idx)`` (a max over points), per pair.

    Branch and bound: the maximum over a vertex subset bounds the full maximum
    from below, so a symmetry whose subset error already reaches the best full
    error found (or ``cap``) cannot be the minimum and is never evaluated in full.
    Exact where the result is below ``cap``; at or above it only means "at least cap".
    """
    pair = np.repeat(np.arange(n_pairs), n_syms)
    sym = np.tile(np.arange(n_syms), n_pairs)
    if n_syms == 1 or len(points) <= 2 * SUBSET_SIZE:
        return evaluate(points, pair, sym).reshape(n_pairs, n_syms).min(axis=1)
    lower = evaluate(points[_subset(points)], pair, sym).reshape(n_pairs, n_syms)
    k0 = lower.argmin(axis=1)
    best = evaluate(points, np.arange(n_pairs), k0)
    bound = np.minimum(best, cap)[:, None]
    cand = lower < bound
    cand[np.arange(n_pairs), k0] = False
    pi, ki = np.nonzero(cand)
    if len(pi):
        full = evaluate(points, pi, ki)
        np.minimum.at(best, pi, full)
    return best


def _monomials(points: np.ndarray) -> np.ndarray:
    """(N, 10) features whose dot with :func:`_quadratic_coefs` is ``||A p + b||^2``."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    one = np.ones_like(x)
    return np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z, one], axis=1)


def _quadratic_coefs(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P, 10) coefficients of ``||A p + b||^2`` for (P, 3, 3) A and (P, 3) b."""
    M = np.einsum("pki,pkj->pij", A, A)  # A^T A
    c = np.einsum("pki,pk->pi", A, b)  # A^T b
    d = np.einsum("pk,pk->p", b, b)
    return np.stack([M[:, 0, 0], M[:, 1, 1], M[:, 2, 2], M[:, 0, 1], M[:, 0, 2], M[:, 1, 2],
                     c[:, 0], c[:, 1], c[:, 2], d], axis=1)


def _gt_sym_poses(R_g: np.ndarray, t_g: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G, K, 3, 3) and (G, K, 3): the GT poses composed with each symmetry, ``P_g S``."""
    R = R_g[:, None] @ S[None, :, :3, :3]
    t = (R_g[:, None] @ S[None, :, :3, 3:])[..., 0] + t_g[:, None]
    return R, t


def mssd_matrix(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    vertices: np.ndarray,
    symmetries: np.ndarray,
    cap: float | None = None,
) -> np.ndarray:
    """MSSD of every estimate against every GT pose, in mm.

    ``||R_e x + t_e - R_g (S_R x + S_t) - t_g||^2`` is a quadratic form in x,
    so each (estimate, GT, symmetry) triple costs one 10-vector and the
    maximum over vertices is one matrix product with the vertices' monomials.

    Args:
        R_est, t_est: (E, 3, 3) and (E, 3) estimated poses (mm).
        R_gt, t_gt: (G, 3, 3) and (G, 3) GT poses (mm).
        vertices: (N, 3) model vertices in mm.
        symmetries: (K, 4, 4) symmetry transforms (identity included).
        cap: errors are exact below ``cap`` mm; a value at or above it only means
            "at least cap" (lets symmetries be pruned). None: exact everywhere.

    Returns:
        (E, G) float64 errors in mm.
    """
    R_e, t_e = _as_stack(R_est, t_est)
    R_g, t_g = _as_stack(R_gt, t_gt)
    S = np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
    E, G, K = len(R_e), len(R_g), len(S)
    if E == 0 or G == 0:
        return np.zeros((E, G))
    RgS, tgS = _gt_sym_poses(R_g, np.zeros_like(t_g), S)  # translation part added below, exactly
    A = (R_e[:, None, None] - RgS[None]).reshape(E * G, K, 3, 3)
    b = ((t_e[:, None, None] - t_g[None, :, None]) - tgS[None]).reshape(E * G, K, 3)

    def evaluate(points: np.ndarray, pair: np.ndarray, sym: np.ndarray) -> np.ndarray:
        phi = _monomials(points)
        coefs = _quadratic_coefs(A[pair, sym], b[pair, sym])
        step = max(1, CHUNK_ELEMENTS // max(1, len(phi)))
        worst = np.empty(len(coefs))
        for start in range(0, len(coefs), step):
            worst[start:start + step] = (phi @ coefs[start:start + step].T).max(axis=0)
        return np.sqrt(np.maximum(worst, 0.0))

    pts = np.asarray(vertices, dtype=np.float64)
    cap = np.inf if cap is None else float(cap)
    return _min_over_symmetries(evaluate, pts, E * G, K, cap).reshape(E, G)


def mspd_matrix(
    R_est: np.ndarray,
    t_est: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    vertices: np.ndarray,
    symmetries: np.ndarray,
    camera: CameraIntrinsics,
    cap: float | None = None,
) -> np.ndarray:
    """MSPD of every estimate against every GT pose, in pixels.

    Args:
        R_est, t_est: (E, 3, 3) and (E, 3) estimated poses (mm).
        R_gt, t_gt: (G, 3, 3) and (G, 3) GT poses (mm).
        vertices: (N, 3) model vertices in mm.
        symmetries: (K, 4, 4) symmetry transforms (identity included).
        camera: the image's intrinsics.
        cap: errors are exact below ``cap`` px; at or above it only "at least cap".

    Returns:
        (E, G) float64 errors in pixels (not yet normalised by image width).
    """
    R_e, t_e = _as_stack(R_est, t_est)
    R_g, t_g = _as_stack(R_gt, t_gt)
    S = np.asarray(symmetries, dtype=np.float64).reshape(-1, 4, 4)
    E, G, K = len(R_e), len(R_g), len(S)
    if E == 0 or G == 0:
        return np.zeros((E, G))
    RgS, tgS = _gt_sym_poses(R_g, t_g, S)
    RgS, tgS = RgS.reshape(G * K, 3, 3), tgS.reshape(G * K, 3)

    def evaluate(points: np.ndarray, pair: np.ndarray, sym: np.ndarray) -> np.ndarray:
        # Pixel differences need no principal point: u_e - u_g = fx (x_e / z_e - x_g / z_g).
        e_idx, gk = pair // G, (pair % G) * K + sym
        with np.errstate(divide="ignore", invalid="ignore"):
            est = points @ R_e.transpose(0, 2, 1) + t_e[:, None]  # (E, n, 3)
            ue, ve = (camera.fx * est[..., 0] / est[..., 2]).T, (camera.fy * est[..., 1] / est[..., 2]).T  # (n, E)
            out = np.empty(len(pair))
            step = max(1, CHUNK_ELEMENTS // max(1, 3 * len(points)))
            for start in range(0, len(pair), step):
                sl = slice(start, start + step)
                cam = (points @ RgS[gk[sl]].reshape(-1, 3).T).reshape(len(points), -1, 3) + tgS[gk[sl]]  # (n, c, 3)
                du = ue[:, e_idx[sl]] - camera.fx * cam[..., 0] / cam[..., 2]
                dv = ve[:, e_idx[sl]] - camera.fy * cam[..., 1] / cam[..., 2]
                d2 = (du * du + dv * dv).max(axis=0)
                out[sl] = np.sqrt(np.where(np.isnan(d2), np.inf, d2))
        return out

    pts = np.asarray(vertices, dtype=np.float64)
    cap = np.inf if cap is None else float(cap)
    return _min_over_symmetries(evaluate, pts, E * G, K, cap).reshape(E, G)


def distance_factor(camera: CameraIntrinsics, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """(h, w) float64 ``||((u - cx) / fx, (v - cy) / fy, 1)||``: depth times it is distance.

    ``window`` = (x0, y0, x1, y1), exclusive ends, selects a crop of the image.
    """
    x0, y0, x1, y1 = window if window is not None else (0, 0, camera.width, camera.height)
    x = (np.arange(x0, x1, dtype=np.float64) - camera.cx) / camera.fx
    y = (np.arange(y0, y1, dtype=np.float64) - camera.cy) / camera.fy
    return np.sqrt(x[None, :] ** 2 + y[:, None] ** 2 + 1.0)


def visibility_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """bop19 visibility: the model surface is visible where it is rendered and not
    more than ``delta`` mm behind the test surface, or where the test depth is missing."""
    return (dist_model > 0) & ((dist_model - dist_test <= delta) | (dist_test == 0))


def vsd_errors(
    dist_test: np.ndarray,
    dist_est: np.ndarray,
    dist_gt: np.ndarray,
    delta: float,
    taus: np.ndarray,
) -> np.ndarray:
    """VSD for each misalignment tolerance, from distance images (mm) of one crop.

    Args:
        dist_test: (h, w) distance image of the test depth (0 = missing).
        dist_est, dist_gt: (h, w) distance images of the model rendered at the
            estimated and the GT pose (0 = background).
        delta: visibility tolerance in mm.
        taus: (T,) misalignment tolerances in mm.

    Returns:
        (T,) errors in [0, 1]; 1 everywhere when neither model part is visible.
    """
    taus = np.asarray(taus, dtype=np.float64)
    visib_gt = visibility_mask(dist_test, dist_gt, delta)
    visib_est = visibility_mask(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    n_union = int((visib_gt | visib_est).sum())
    if n_union == 0:
        return np.ones(len(taus))
    dists = np.sort(np.abs(dist_gt[inter] - dist_est[inter]))
    n_inter = len(dists)
    costly = n_inter - np.searchsorted(dists, taus, side="left")  # #(dist >= tau) per tau
    return (costly + (n_union - n_inter)) / float(n_union)


def spheres_overlap(radius: float, t1: np.ndarray, t2: np.ndarray) -> bool:
    """bop_toolkit's rough test whether two bounding spheres' projections overlap.

    Where it says no, VSD is 1 without rendering (as in bop_toolkit).
    """
    t1, t2 = np.asarray(t1, dtype=np.float64), np.asarray(t2, dtype=np.float64)
    if t1[2] <= 0 or t2[2] <= 0:
        return False
    dist = np.linalg.norm(t1[:2] / t1[2] - t2[:2] / t2[2])
    return bool(dist < radius * (1.0 / t1[2] + 1.0 / t2[2]))
