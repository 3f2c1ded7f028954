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

__all__ = ["CandidateSet", "transform_distance", "consistent_counts"]


def transform_distance(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """(K, L) approximate displacement in mm of points ``radius`` mm from the origin between transforms.

    Args:
        a: (K, 4, 4) transforms; b: (L, 4, 4) transforms (mm).
        radius: object radius in mm (half the diameter).
    """
    dR = np.linalg.norm(a[:, None, :3, :3] - b[None, :, :3, :3], axis=(2, 3))  # 2 sqrt(2) sin(theta / 2)
    dt = np.linalg.norm(a[:, None, :3, 3] - b[None, :, :3, 3], axis=2)
    return radius * dR / np.sqrt(2.0) + dt


@dataclass(frozen=True)
class CandidateSet:
    """Symmetry transforms, the representatives to render, and each transform's cell.

    Attributes:
        transforms: (K, 4, 4) float64 proper symmetry transforms, identity first.
        reps: (R,) int indices into ``transforms`` of the representatives, identity (0) first.
        cell: (K,) int, the position in ``reps`` of each transform's nearest representative.
        spacing: largest distance (mm, see :func:`transform_distance`) from a transform to its representative.
    """

    transforms: np.ndarray
    reps: np.ndarray
    cell: np.ndarray
    spacing: float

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
        return cls(T, reps_arr, cell, float(nearest.max()))

    def members(self, r: int) -> np.ndarray:
        """Indices into ``transforms`` of the cell of representative number ``r``."""
        return np.flatnonzero(self.cell == r)


def consistent_counts(
    pose: np.ndarray,
    candidates: np.ndarray,
    model_points: np.ndarray,
    scene_points: np.ndarray,
    scene_index: np.ndarray,
    K: np.ndarray,
    tol_px: float,
) -> np.ndarray:
    """Per candidate symmetry, the distinct scene keypoints whose matched model point projects onto them.

    Args:
        pose: (4, 4) the hypothesis's object-to-camera transform (mm).
        candidates: (J, 4, 4) symmetry transforms S; candidate pose = pose @ S.
        model_points: (M, 3) model coordinates (mm) of the matched rendered keypoints.
        scene_points: (M, 2) image pixels (x, y) of the scene keypoints they matched.
        scene_index: (M,) ids of those scene keypoints (a scene keypoint counts once).
        K: (3, 3) camera intrinsics.
        tol_px: reprojection tolerance in pixels.

    Returns:
        (J,) int counts.
    """
    J, M = len(candidates), len(model_points)
    if J == 0 or M == 0:
        return np.zeros(J, np.int64)
    T = pose[None] @ candidates  # (J, 4, 4)
    cam = np.einsum("jab,mb->jma", T[:, :3, :3], model_points) + T[:, None, :3, 3]
    z = np.maximum(cam[..., 2], 1e-6)
    uv = np.stack([K[0, 0] * cam[..., 0] / z + K[0, 2], K[1, 1] * cam[..., 1] / z + K[1, 2]], axis=-1)
    ok = (np.linalg.norm(uv - scene_points[None], axis=-1) < tol_px) & (cam[..., 2] > 0)  # (J, M)
    ids = np.unique(scene_index, return_inverse=True)[1].reshape(-1)
    seen = np.zeros((J, int(ids.max()) + 1), bool)
    jj, mm = np.nonzero(ok)
    seen[jj, ids[mm]] = True
    return seen.sum(axis=1)
