"""A structured-light depth sensor model (Kinect / PrimeSense-like) and camera colour noise.

Applied to a rendered depth image (mm) with its normals:

* axial noise ``sigma(z) = a + b z^2`` (z in m; Khoshelham & Elberink 2012
  found the random error growing quadratically with distance), growing further
  towards grazing angles (Nguyen et al. 2012);
* no depth where the surface is seen at a grazing angle (the speckle pattern
  does not return), ramping from ``grazing_start_deg`` to ``grazing_stop_deg``;
* projector shadows: the projector sits ``baseline_mm`` to the right of the
  camera, so surfaces just left of a nearer edge get no pattern;
* random dropout along depth discontinuities, and a few small holes;
* range limits, then quantisation to ``depth_scale`` mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..types import CameraIntrinsics

__all__ = ["DepthSensor", "color_noise"]


@dataclass(frozen=True)
class DepthSensor:
    """Parameters of the depth model (lengths in mm)."""

    depth_scale: float = 0.1
    sigma_a_mm: float = 0.5
    sigma_b_mm_per_m2: float = 1.5
    sigma_angle: float = 0.1
    grazing_start_deg: float = 72.0
    grazing_stop_deg: float = 84.0
    baseline_mm: float = 75.0
    shadow_dropout: float = 0.9
    edge_jump_mm: float = 12.0
    edge_dropout: float = 0.5
    holes: float = 1.5
    min_mm: float = 250.0
    max_mm: float = 3000.0

    def sigma(self, z_mm: np.ndarray, angle_rad: np.ndarray | float = 0.0) -> np.ndarray:
        """Axial noise std (mm) at depth ``z_mm`` and incidence angle ``angle_rad`` (0 = head on)."""
        z = np.asarray(z_mm, np.float64) / 1000.0
        a = np.clip(np.asarray(angle_rad, np.float64), 0.0, np.radians(89.0))
        grazing = self.sigma_angle * z**1.5 * a**2 / (np.pi / 2 - a) ** 2
        return self.sigma_a_mm + self.sigma_b_mm_per_m2 * z**2 + grazing

    def incidence(self, normals: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
        """(H, W) angle (rad) between each pixel's surface normal and its viewing ray."""
        h, w = normals.shape[:2]
        dx = ((np.arange(w, dtype=np.float32) - camera.cx) / camera.fx)[None, :]
        dy = ((np.arange(h, dtype=np.float32) - camera.cy) / camera.fy)[:, None]
        n = np.asarray(normals, np.float32)
        cos = np.abs(n[..., 0] * dx + n[..., 1] * dy + n[..., 2]) / np.sqrt(dx * dx + dy * dy + 1.0)
        return np.arccos(np.clip(cos, 0.0, 1.0))

    def shadow(self, depth: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
        """(H, W) bool: pixels the projector (``baseline_mm`` to the right) cannot light.

        A point seen at column u and depth z sits at projector column
        ``u - f b / z``. It is in shadow when a point further right in the row
        reaches a smaller projector column: that nearer surface blocks the
        projector's ray (a running minimum from the right, per row).
        """
        valid = depth > 0
        u = np.arange(depth.shape[1], dtype=np.float64)[None, :]
        proj = np.where(valid, u - camera.fx * self.baseline_mm / np.maximum(depth, 1e-3), np.inf)
        right_min = np.minimum.accumulate(proj[:, ::-1], axis=1)[:, ::-1]
        blocked = np.full(depth.shape, np.inf)
        blocked[:, :-1] = right_min[:, 1:]
        return valid & (blocked < proj - 0.5)

    def edges(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) bool: pixels next to a depth jump of more than ``edge_jump_mm`` (or to missing depth)."""
        d = depth.astype(np.float32)
        jump = np.zeros(d.shape, bool)
        for axis in (0, 1):
            diff = np.abs(np.diff(d, axis=axis)) > self.edge_jump_mm
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            jump[tuple(lo)] |= diff
            jump[tuple(hi)] |= diff
        return jump & (d > 0)

    def measure(self, depth: np.ndarray, normals: np.ndarray, camera: CameraIntrinsics,
                rng: np.random.Generator) -> np.ndarray:
        """The sensor's (H, W) float32 depth (mm, 0 = missing) of a rendered ``depth`` and its ``normals``."""
        import cv2

        depth = np.asarray(depth, np.float32)
        valid = depth > 0
        angle = self.incidence(normals, camera)
        noise = rng.standard_normal(depth.shape, dtype=np.float32)
        noisy = depth + noise * self.sigma(depth, angle).astype(np.float32)
        drop = np.zeros(depth.shape, bool)
        lo, hi = np.radians(self.grazing_start_deg), np.radians(self.grazing_stop_deg)
        p_graze = np.clip((angle - lo) / (hi - lo), 0.0, 1.0)
        drop |= rng.random(depth.shape, dtype=np.float32) < p_graze
        drop |= self.shadow(depth, camera) & (rng.random(depth.shape, dtype=np.float32) < self.shadow_dropout)
        edge = cv2.dilate(self.edges(depth).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        drop |= edge & (rng.random(depth.shape, dtype=np.float32) < self.edge_dropout)
        drop |= self._holes(depth.shape, rng)
        keep = valid & ~drop & (noisy >= self.min_mm) & (noisy <= self.max_mm)
        out = np.where(keep, np.round(noisy / self.depth_scale) * self.depth_scale, 0.0)
        return out.astype(np.float32)

    def _holes(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        import cv2

        mask = np.zeros(shape, np.uint8)
        for _ in range(int(rng.poisson(self.holes))):
            centre = (int(rng.integers(0, shape[1])), int(rng.integers(0, shape[0])))
            axes = (int(rng.integers(2, 14)), int(rng.integers(2, 10)))
            cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        return mask > 0


def color_noise(rgb: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
    """A camera's look: white-balance gains, slight blur (sigma 0-0.8 px) and pixel noise (uint8)."""
    import cv2

    img = rgb.astype(np.float32) * rng.uniform(0.92, 1.08, 3).astype(np.float32)
    blur = float(rng.uniform(0.0, 0.8))
    if blur > 0.2:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sigma)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
