"""VSD of estimates against GT poses: renders in a window around each model, cached per pose."""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..types import CameraIntrinsics, ObjectModel, Pose
from .pose_errors import distance_factor, spheres_overlap, vsd_errors

__all__ = ["VsdRenderer", "model_window", "vsd_delta"]

Window = tuple[int, int, int, int]


def model_window(vertices: np.ndarray, pose: Pose, camera: CameraIntrinsics) -> Window | None:
    """(x0, y0, x1, y1), exclusive ends, of the pixels the posed model can cover; None if none.

    A pixel is covered when its centre falls in a projected triangle, and every
    projected triangle lies in the box of the projected vertices. A model
    reaching behind the camera gets the whole image.
    """
    pts = vertices @ pose.R.T + pose.t
    if (pts[:, 2] <= 1e-6).any():
        return (0, 0, camera.width, camera.height) if (pts[:, 2] > 1e-6).any() else None
    uv = camera.project(pts)
    x0, y0 = np.floor(uv.min(axis=0)).astype(int)
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(camera.width, x1), min(camera.height, y1)
    if x1 <= x0 or y1 <= y0:
        return None
    return (int(x0), int(y0), int(x1), int(y1))


def _union(a: Window, b: Window) -> Window:
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def _paste(window: Window, crop_window: Window, crop: np.ndarray) -> np.ndarray:
    """``crop`` (of ``crop_window``) placed in a zero array covering ``window``."""
    x0, y0 = crop_window[0] - window[0], crop_window[1] - window[1]
    out = np.zeros((window[3] - window[1], window[2] - window[0]))
    out[y0:y0 + crop.shape[0], x0:x0 + crop.shape[1]] = crop
    return out


class VsdRenderer:
    """Computes VSD of poses of one image's objects, one render per distinct pose.

    Rendering is ray casting with open3d, as :mod:`posekit.render` does it, but
    with one prebuilt scene per model (the rays move, not the mesh), about 5x
    faster for the small windows evaluation needs. Each pose is rendered once
    (in the window its model can cover) and kept as
    a distance-image crop until :meth:`new_image`; the test depth converts to a
    distance image once per image.

    Args:
        models: the evaluation models by obj_id (``BopDataset.models_eval()``).
    """

    def __init__(self, models: Mapping[int, ObjectModel]) -> None:
        self.models = dict(models)
        self._vertices = {obj_id: m.mesh.vertices.astype(np.float64) for obj_id, m in self.models.items()}
        self._scenes: dict[int, object] = {}
        self._cache: dict[tuple, tuple[Window, np.ndarray] | None] = {}
        self.camera: CameraIntrinsics | None = None
        self.dist_test: np.ndarray | None = None
        self.renders = 0

    def _scene(self, obj_id: int):
        """open3d ray-casting scene of one model in its own frame, built once."""
        if obj_id not in self._scenes:
            from .._open3d import open3d

            o3d = open3d()
            mesh = self.models[obj_id].mesh
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                                o3d.core.Tensor(np.ascontiguousarray(mesh.faces, np.uint32)))
            self._scenes[obj_id] = scene
        return self._scenes[obj_id]

    def depth(self, obj_id: int, pose: Pose, window: Window) -> np.ndarray:
        """(h, w) float32 depth (mm, 0 = background) of the model at ``pose`` inside ``window``.

        The same rays as :func:`posekit.render.pixel_rays` (through pixel centres,
        z = 1), cast in the object's frame: ``R^T (d - t)``. Moving the rays
        instead of the mesh keeps one acceleration structure per model.
        """
        from .._open3d import open3d
        from ..render import pixel_rays

        o3d = open3d()
        rays = pixel_rays(self.camera, window)
        R = pose.R.astype(np.float32)
        rays[..., :3] = (-(pose.R.T @ pose.t)).astype(np.float32)
        rays[..., 3:] = rays[..., 3:] @ R  # rows d -> R^T d
        t_hit = self._scene(obj_id).cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))["t_hit"].numpy()
        self.renders += 1
        return np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)

    def new_image(self, depth_test: np.ndarray, camera: CameraIntrinsics) -> None:
        """Start an image: its (H, W) depth in mm (0 = missing) and camera."""
        self.camera = camera
        self.dist_test = np.asarray(depth_test, dtype=np.float64) * distance_factor(camera)
        self._cache.clear()

    def _render(self, key: tuple, obj_id: int, pose: Pose) -> tuple[Window, np.ndarray] | None:
        """(window, distance crop) of the model at ``pose``; None if it covers no pixel."""
        if key not in self._cache:
            window = model_window(self._vertices[obj_id], pose, self.camera)
            entry = None
            if window is not None:
                crop = self.depth(obj_id, pose, window).astype(np.float64) * distance_factor(self.camera, window)
                entry = (window, crop) if crop.any() else None
            self._cache[key] = entry
        return self._cache[key]

    def errors(self, obj_id: int, est: Pose, est_key: tuple, gt: Pose, gt_key: tuple,
               delta: float, taus_mm: np.ndarray) -> np.ndarray:
        """(T,) VSD of pose ``est`` against ``gt`` for each tau (mm); keys name the cached renders."""
        radius = 0.5 * self.models[obj_id].diameter
        if not spheres_overlap(radius, est.t, gt.t):
            return np.ones(len(taus_mm))
        r_gt = self._render(gt_key, obj_id, gt)
        r_est = self._render(est_key, obj_id, est)
        if r_gt is None and r_est is None:
            return np.ones(len(taus_mm))
        windows = [r[0] for r in (r_gt, r_est) if r is not None]
        window = windows[0] if len(windows) == 1 else _union(*windows)
        x0, y0, x1, y1 = window
        test = self.dist_test[y0:y1, x0:x1]
        d_gt = _paste(window, *r_gt) if r_gt is not None else np.zeros_like(test)
        d_est = _paste(window, *r_est) if r_est is not None else np.zeros_like(test)
        return vsd_errors(test, d_est, d_gt, delta, taus_mm)


def vsd_delta(dataset_name: str) -> float:
    """BOP's visibility tolerance: 5 mm for ITODD, 15 mm otherwise."""
    return 5.0 if dataset_name.lower().startswith("itodd") else 15.0

