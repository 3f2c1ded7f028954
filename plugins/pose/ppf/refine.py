"""Hypothesis refinement (point-to-plane ICP, open3d) and scoring against the depth image."""
from __future__ import annotations

import math

import numpy as np
import torch

from posekit._open3d import open3d
from posekit.types import CameraIntrinsics

__all__ = ["icp_refine", "consistency_scores"]


def icp_refine(
    R: np.ndarray,
    t: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    scene_points: np.ndarray,
    scene_normals: np.ndarray,
    max_distance: float,
    iterations: int = 30,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Point-to-plane ICP of the camera-facing model points onto the scene points.

    Args:
        R, t: initial object-to-camera pose (3, 3), (3,) mm.
        model_points, model_normals: (M, 3) model samples in object coordinates.
        scene_points, scene_normals: (S, 3) target points in the camera frame (mm).
        max_distance: correspondence distance in mm.

    Returns:
        The refined R, t and the inlier fitness (fraction of model points matched).
    """
    o3d = open3d()
    cam_n = model_normals @ R.T
    cam_p = model_points @ R.T + t
    facing = (cam_n * cam_p).sum(1) < 0
    if facing.sum() < 6 or len(scene_points) < 6:
        return R, t, 0.0
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model_points[facing].astype(np.float64)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene_points.astype(np.float64)))
    dst.normals = o3d.utility.Vector3dVector(scene_normals.astype(np.float64))
    init = np.eye(4)
    init[:3, :3], init[:3, 3] = R, t
    reg = o3d.pipelines.registration
    result = reg.registration_icp(
        src, dst, max_distance, init,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations),
    )
    T = np.asarray(result.transformation)
    Rn = T[:3, :3]
    u, _, vt = np.linalg.svd(Rn)  # re-orthonormalise against drift
    Rn = u @ vt
    if np.linalg.det(Rn) < 0:
        return R, t, 0.0
    return Rn, T[:3, 3].copy(), float(result.fitness)


def consistency_scores(
    R: torch.Tensor,
    t: torch.Tensor,
    model_points: torch.Tensor,
    model_normals: torch.Tensor,
    depth: torch.Tensor,
    normals: torch.Tensor,
    normal_valid: torch.Tensor,
    camera: CameraIntrinsics,
    tolerance: float,
    max_normal_angle_deg: float = 35.0,
    region: torch.Tensor | None = None,
) -> torch.Tensor:
    """Scores in [0, 1] of poses (H, 3, 3), (H, 3) against the observed depth.

    Each camera-facing model point that projects into the image is
    *supported* if the observed depth there is within ``tolerance`` mm and the
    scene normal agrees (angle < ``max_normal_angle_deg``), *in free space*
    (a violation: the model lies in front of what the sensor saw) if it is
    nearer than the observed depth by more than ``tolerance``, and occluded if
    farther. score = (supported - violations) / camera-facing points, clipped
    at 0: an occluded object scores lower than a fully visible one, a pose
    floating in front of the scene scores 0. ``region`` (H_img, W_img) bool
    optionally restricts support to a detection's (dilated) mask.

    Args:
        depth: (H_img, W_img) observed depth in mm (0 = missing).
        normals, normal_valid: (H_img, W_img, 3) scene normals and their validity.
    """
    H, W = depth.shape
    p = model_points[None] @ R.transpose(1, 2) + t[:, None, :]  # (H, M, 3)
    n = model_normals[None] @ R.transpose(1, 2)
    facing = (n * p).sum(-1) < 0
    z = p[..., 2].clamp_min(1e-6)
    u = torch.round(p[..., 0] / z * camera.fx + camera.cx).long()
    v = torch.round(p[..., 1] / z * camera.fy + camera.cy).long()
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (p[..., 2] > 0)
    uc, vc = u.clamp(0, W - 1), v.clamp(0, H - 1)
    z_obs = depth[vc, uc]
    has = inside & (z_obs > 0)
    diff = p[..., 2] - z_obs
    cos_lim = math.cos(math.radians(max_normal_angle_deg))
    n_obs = normals[vc, uc]
    agree = ((n_obs * n).sum(-1) > cos_lim) & normal_valid[vc, uc]
    supported = facing & has & (diff.abs() < tolerance) & agree
    if region is not None:
        supported &= region[vc, uc]
    violating = facing & has & (diff < -tolerance)
    total = (facing & inside).sum(1).clamp_min(1)
    score = (supported.sum(1) - violating.sum(1)).float() / total.float()
    return score.clamp(0.0, 1.0)


def render_scores(
    raycaster,
    key,
    poses: list,
    depth: np.ndarray,
    camera: CameraIntrinsics,
    tolerance: float,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Scores in [0, 1] of poses from their rendered depth against the observed depth.

    The model is rendered at each pose (in the window it covers, and the mask's).
    A rendered pixel *agrees* where the observed depth is within ``tolerance``
    mm, *violates* where the model would lie in front of what the sensor saw
    by more than that (free space), and is occluded where it lies behind.

    Without a mask: score = (agreeing - violating) / rendered pixels, so a
    hidden or floating pose scores low. With a detection mask: score =
    (mask pixels explained by agreeing render pixels) / (mask pixels with depth)
    times (1 - violating / rendered): the pose must explain the detected
    instance and must not contradict the depth around it.

    Args:
        raycaster: a :class:`posekit.render.ModelRaycaster` holding the mesh under ``key``.
        poses: posekit Poses.
        depth: (H, W) observed depth in mm, 0 = missing.
        mask: optional (H, W) bool detection mask.
    """
    out = np.zeros(len(poses))
    mask_box = None
    if mask is not None:
        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            return out
        mask_box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    for i, pose in enumerate(poses):
        win = raycaster.window(key, pose, camera)
        if win is None:
            continue
        if mask_box is not None:
            win = (min(win[0], mask_box[0]), min(win[1], mask_box[1]), max(win[2], mask_box[2]), max(win[3], mask_box[3]))
        x0, y0, x1, y1 = win
        rendered = raycaster.depth(key, pose, camera, win)
        observed = depth[y0:y1, x0:x1]
        r = rendered > 0
        n_r = int(r.sum())
        if n_r == 0:
            continue
        both = r & (observed > 0)
        diff = rendered - observed
        agree = both & (np.abs(diff) < tolerance)
        violate = both & (diff < -tolerance)
        if mask is None:
            out[i] = max(0.0, (agree.sum() - violate.sum()) / n_r)
        else:
            m = mask[y0:y1, x0:x1]
            with_depth = int((m & (observed > 0)).sum())
            if with_depth == 0:
                continue
            out[i] = (agree & m).sum() / with_depth * (1.0 - violate.sum() / n_r)
    return np.clip(out, 0.0, 1.0)
