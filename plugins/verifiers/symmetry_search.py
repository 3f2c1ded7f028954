"""The candidate symmetric poses of one object and their reprojection check.

A long list of symmetry transforms (a can's 72 rotations about its axis times
its flip) is rendered only at a few representatives, spread by farthest-point
sampling; every transform belongs to the cell of its nearest representative
and is scored with the matches found in that representative's render. Each
match joins a rendered keypoint, whose model point is known from the render,
to a scene keypoint: under the right symmetric pose the model point projects
onto the scene keypoint.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CandidateSet", "transform_distance", "distinct_modulo", "project", "transfer", "consistent_counts"]


def transform_distance(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(K, L) approximate displacement in mm of points ``radius`` mm from the origin between transforms.

    Args:
        a: (K, 4, 4) transforms; b: (L, 4, 4) transforms (mm).
        radius: object radius in mm (half the diameter).
    """
    dR = np.linalg.norm(a[:, None, :3, :3] - b[None, :, :3, :3], axis=(2, 3))  # 2 sqrt(2) sin(theta / 2)
    dt = np.linalg.norm(a[:, None, :3, 3] - b[None, :, :3, 3], axis=2)
    return radius * dR / np.sqrt(2.0) + dt


def distinct_modulo(transforms: np.ndarray, equivalent: np.ndarray, radius: float, tol: float) -> np.ndarray:
    """Indices of ``transforms`` that the texture can tell apart: one per class of ``G ~ G @ S``, S in ``equivalent``.

    Poses ``pose @ G`` and ``pose @ G @ S`` look the same when ``S`` is a
    texture-aware symmetry (the evaluation's), so only one of them is a candidate.

    Args:
        transforms: (K, 4, 4) geometric symmetries, identity first.
        equivalent: (L, 4, 4) texture-aware symmetries (identity included).
        radius: object radius in mm; tol: mm (see :func:`transform_distance`).

    Returns:
        (K',) increasing indices into ``transforms``, 0 first.
    """
    T = np.asarray(transforms, np.float64)
    E = np.asarray(equivalent, np.float64)
    if len(E) <= 1:
        return np.arange(len(T))
    inv = np.linalg.inv(T)
    left = np.ones(len(T), bool)
    keep = []
    for i in range(len(T)):  # over classes (a few hundred transforms at most), vectorised within
        if not left[i]:
            continue
        keep.append(i)
        same = transform_distance(inv[i][None] @ T[left], E, radius).min(axis=1) <= tol
        left[np.flatnonzero(left)[same]] = False
    return np.array(keep, np.int64)


@dataclass(frozen=True)
class CandidateSet:
    """Symmetry transforms, the representatives to render, and each transform's cell.

    Attributes:
        transforms: (K, 4, 4) float64 proper symmetry transforms, identity first.
        reps: (R,) int indices into ``transforms`` of the representatives, identity (0) first.
        cell: (K,) int, the position in ``reps`` of each transform's nearest representative.
        spacing: largest distance (mm, see :func:`transform_distance`) from a transform to its representative.
        radius: the object's radius (mm) the distances were measured with.
    """

    transforms: np.ndarray
    reps: np.ndarray
    cell: np.ndarray
    spacing: float
    radius: float = 1.0

    @classmethod
    def build(cls, transforms: np.ndarray, max_reps: int, radius: float) -> CandidateSet:
        """Farthest-point sample at most ``max_reps`` representatives from ``transforms`` (identity first)."""
        T = np.asarray(transforms, np.float64)
        T = T[np.linalg.det(T[:, :3, :3]) > 0]  # a reflection is no pose
        dist = transform_distance(T, T, radius)
        reps = [0]
        nearest = dist[:, 0].copy()
        while len(reps) < min(max_reps, len(T)):
            far = int(np.argmax(nearest))
            if nearest[far] <= 1e-9:
                break
            reps.append(far)
            nearest = np.minimum(nearest, dist[:, far])
        reps_arr = np.array(reps, np.int64)
        cell = np.argmin(dist[:, reps_arr], axis=1)
        cell[reps_arr] = np.arange(len(reps_arr))  # a representative is in its own cell (ties)
        return cls(T, reps_arr, cell, float(nearest.max()), float(radius))

    def members(self, r: int) -> np.ndarray:
        """Indices into ``transforms`` of the cell of representative number ``r``."""
        return np.flatnonzero(self.cell == r)


def project(T: np.ndarray, points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (J, M, 2) and depths (J, M) in mm of model points (M, 3) under J object-to-camera transforms (J, 4, 4)."""
    cam = np.matmul(points[None], T[:, :3, :3].transpose(0, 2, 1)) + T[:, None, :3, 3]
    z = np.maximum(cam[..., 2], 1e-6)
    uv = np.stack([K[0, 0] * cam[..., 0] / z + K[0, 2], K[1, 1] * cam[..., 1] / z + K[1, 2]], axis=-1)
    return uv, cam[..., 2]


def transfer(pose: np.ndarray, sources: np.ndarray, target: np.ndarray, cam_points: np.ndarray,
             K: np.ndarray) -> np.ndarray:
    """Where the render at ``pose @ target`` shows the model point seen at ``cam_points`` under ``pose @ S_j``.

    Args:
        pose: (4, 4) object-to-camera transform (mm).
        sources: (J, 4, 4) symmetry transforms S_j.
        target: (4, 4) the rendered symmetry transform.
        cam_points: (N, 3) camera points (mm) on the model's surface (shared by every symmetric pose).

    Returns:
        (J, N, 2) pixels in the render at ``pose @ target``.
    """
    inv = np.linalg.inv(pose[None] @ sources)  # camera -> model under S_j
    T = (pose @ target)[None] @ inv
    return project(T, cam_points, K)[0].reshape(len(sources), len(cam_points), 2)


def consistent_counts(
    pose: np.ndarray,
    candidates: np.ndarray,
    model_points: np.ndarray,
    scene_points: np.ndarray,
    scene_index: np.ndarray,
    K: np.ndarray,
    tol_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate symmetry, the scene keypoints whose matched model point projects onto them.

    Args:
        pose: (4, 4) the hypothesis's object-to-camera transform (mm).
        candidates: (J, 4, 4) symmetry transforms S; candidate pose = pose @ S.
        model_points: (M, 3) model coordinates (mm) of the matched rendered keypoints.
        scene_points: (M, 2) image pixels (x, y) of the scene keypoints they matched.
        scene_index: (M,) ids of those scene keypoints (a scene keypoint counts once).
        K: (3, 3) camera intrinsics.
        tol_px: reprojection tolerance in pixels.

    Returns:
        (J,) int counts of distinct scene keypoints within ``tol_px``, and (J,) float
        soft counts: each distinct scene keypoint adds ``1 - (e / tol)^2`` for its best
        reprojection error ``e`` below the tolerance, so that the more accurate of two
        neighbouring symmetric poses scores higher.
    """
    J, M = len(candidates), len(model_points)
    if J == 0 or M == 0:
        return np.zeros(J, np.int64), np.zeros(J)
    uv, z = project(pose[None] @ candidates, model_points, K)
    err = np.linalg.norm(uv - scene_points[None], axis=-1)  # (J, M)
    weight = np.where((err < tol_px) & (z > 0), 1.0 - (err / tol_px) ** 2, 0.0)
    ids = np.unique(scene_index, return_inverse=True)[1].reshape(-1)
    best = np.zeros((J, int(ids.max()) + 1))
    np.maximum.at(best, (np.repeat(np.arange(J), M), np.tile(ids, J)), weight.reshape(-1))
    return (best > 0).sum(axis=1), best.sum(axis=1)
