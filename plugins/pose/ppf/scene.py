"""Scene points and normals from an organised depth image (torch, any device)."""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from posekit.types import CameraIntrinsics

from .features import dot3, sqrt_rounded
from .kernels import use_kernels

__all__ = ["SceneCloud", "organised_cloud", "dominant_plane"]


class SceneCloud:
    """Back-projected points and normals of (a window of) a depth image.

    Attributes:
        points: (h, w, 3) float32 camera coordinates in mm (smoothed).
        normals: (h, w, 3) float32 unit normals facing the camera (0 where invalid).
        valid: (h, w) bool: depth present and a normal could be estimated.
        depth: (h, w) float32 raw depth in mm (0 = missing).
        x0, y0: the window's top-left pixel in the full image.
    """

    def __init__(self, points, normals, valid, depth, x0: int, y0: int) -> None:
        self.points, self.normals, self.valid, self.depth = points, normals, valid, depth
        self.x0, self.y0 = x0, y0

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.valid.shape)


def _box(x: torch.Tensor, r: int) -> torch.Tensor:
    """Sum over (2r+1)^2 windows of (C, h, w), zero padded: along rows, then columns, term by term
    (the compiled pass, ``_numba.organised``, adds in the same order)."""
    h, w = x.shape[-2:]
    pad = F.pad(x, (r, r, r, r))
    rows = pad[..., :, 0:w].clone()
    for k in range(1, 2 * r + 1):
        rows += pad[..., :, k:k + w]
    out = rows[..., 0:h, :].clone()
    for k in range(1, 2 * r + 1):
        out += rows[..., k:k + h, :]
    return out


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a x b of (..., 3), term by term (as the compiled pass)."""
    return torch.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                        a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)


def organised_cloud(
    depth: torch.Tensor,
    camera: CameraIntrinsics,
    roi: tuple[int, int, int, int] | None = None,
    smooth_radius: int = 2,
    normal_radius: int = 2,
    max_jump: float = 0.03,
    clock=None,
    kernels: str = "torch",
) -> SceneCloud:
    """Points and normals of ``depth`` (H, W) mm inside ``roi`` = (x0, y0, x1, y1).

    Depth is smoothed by a valid-weighted box filter of radius ``smooth_radius``
    (pixels whose window straddles a depth jump keep their raw depth); normals
    are the cross product of central differences ``normal_radius`` pixels
    apart, invalid where a neighbour is missing or the depth jumps by more than
    ``max_jump`` times the depth. ``clock``, if given, is called with "cloud" after
    the back-projection and with "normals" at the end (stage timing). ``kernels``
    "auto": on the CPU, one compiled pass does both (the same float32 arithmetic).
    """
    H, W = depth.shape
    x0, y0, x1, y1 = roi if roi is not None else (0, 0, W, H)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    z = depth[y0:y1, x0:x1].float()
    if use_kernels(kernels, z.device):
        from ._numba import organised

        pts, normals, ok = organised(np.ascontiguousarray(z.numpy()), x0, y0, np.float32(camera.fx),
                                     np.float32(camera.fy), np.float32(camera.cx), np.float32(camera.cy),
                                     int(smooth_radius), int(normal_radius), np.float32(max_jump))
        if clock is not None:
            clock("cloud")
        return SceneCloud(torch.from_numpy(pts), torch.from_numpy(normals), torch.from_numpy(ok), z, x0, y0)
    valid = z > 0
    if smooth_radius > 0:
        vz = torch.stack([z * valid, valid.float(), z * z * valid])
        s = _box(vz, smooth_radius)
        n = s[1].clamp_min(1.0)
        mean = s[0] / n
        var = (s[2] / n - mean * mean).clamp_min(0)
        # Smooth only where the window is one surface (std small relative to depth).
        flat = sqrt_rounded(var) < max_jump * z * 0.5
        z = torch.where(valid & flat, mean, z)
    h, w = z.shape
    v, u = torch.meshgrid(torch.arange(y0, y1, device=z.device, dtype=z.dtype),
                          torch.arange(x0, x1, device=z.device, dtype=z.dtype), indexing="ij")
    pts = torch.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], -1)
    if clock is not None:
        clock("cloud")
    r = normal_radius
    normals = torch.zeros_like(pts)
    ok = torch.zeros_like(valid)
    if h > 2 * r and w > 2 * r:
        c = pts[r:-r, r:-r]
        du = pts[r:-r, 2 * r:] - pts[r:-r, : -2 * r]
        dv = pts[2 * r:, r:-r] - pts[: -2 * r, r:-r]
        nrm = _cross(dv, du)
        length = sqrt_rounded(dot3(nrm, nrm))
        nrm = nrm / length.clamp_min(1e-12)[..., None]
        nrm = torch.where((dot3(nrm, c) > 0)[..., None], -nrm, nrm)  # face the camera
        zc = z[r:-r, r:-r]
        neigh = torch.stack([z[r:-r, 2 * r:], z[r:-r, : -2 * r], z[2 * r:, r:-r], z[: -2 * r, r:-r]])
        good = valid[r:-r, r:-r] & (neigh > 0).all(0) & ((neigh - zc).abs() < max_jump * zc).all(0)
        good &= length > 0
        normals[r:-r, r:-r] = torch.where(good[..., None], nrm, torch.zeros_like(nrm))
        ok[r:-r, r:-r] = good
    if clock is not None:
        clock("normals")
    return SceneCloud(pts, normals, ok, depth[y0:y1, x0:x1].float(), x0, y0)


def dominant_plane(
    points: torch.Tensor,
    normals: torch.Tensor,
    tolerance: float,
    *,
    min_fraction: float = 0.2,
    max_angle_deg: float = 20.0,
    hypotheses: int = 64,
    sample: int = 4000,
    seed: int = 0,
) -> torch.Tensor | None:
    """Which points lie on the scene's dominant plane (a supporting table), or None if none dominates.

    RANSAC with one point and its normal per plane hypothesis: the plane with
    the most points within ``tolerance`` (mm) whose normals agree within
    ``max_angle_deg`` wins, is refitted to those points (least squares), and
    counts if it holds at least ``min_fraction`` of the points.

    Args:
        points, normals: (N, 3) camera-frame points (mm) and unit normals.

    Returns:
        (N,) bool inliers of the refitted plane, or None.
    """
    n = len(points)
    if n < 50:
        return None
    gen = torch.Generator().manual_seed(seed)
    dev = points.device
    probe = torch.randperm(n, generator=gen)[:sample].to(dev)
    seeds = probe[torch.randperm(len(probe), generator=gen)[:hypotheses].to(dev)]
    cos_lim = math.cos(math.radians(max_angle_deg))
    P, Nn = points[probe], normals[probe]
    off = ((P[None] - points[seeds][:, None]) * normals[seeds][:, None]).sum(-1).abs()  # (h, sample)
    agree = (Nn[None] * normals[seeds][:, None]).sum(-1) > cos_lim
    support = ((off < tolerance) & agree).sum(1)
    best = int(torch.argmax(support))
    if int(support[best]) < min_fraction * len(probe):
        return None
    s = seeds[best]
    inl = ((((points - points[s]) * normals[s]).sum(-1).abs() < tolerance)
           & ((normals * normals[s]).sum(-1) > cos_lim))
    # Least-squares refit: the normal is the direction of least spread of the inliers.
    Q = points[inl].double()
    c = Q.mean(0)
    _, _, V = torch.linalg.svd(Q - c, full_matrices=False)
    nrm = V[-1].to(points.dtype)
    nrm = nrm if float((nrm * normals[s]).sum()) > 0 else -nrm
    inl = (((points - c.to(points.dtype)) * nrm).sum(-1).abs() < tolerance) & ((normals * nrm).sum(-1) > cos_lim)
    if int(inl.sum()) < min_fraction * n:
        return None
    return inl
