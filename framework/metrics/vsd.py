"""VSD of estimates against GT poses: renders in a window around each model, cached per pose."""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..render import ModelRaycaster, Window
from ..types import CameraIntrinsics, ObjectModel, Pose
from .pose_errors import distance_factor, spheres_overlap, vsd_errors

__all__ = ["VsdRenderer", "vsd_delta"]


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

    Rendering is :class:`posekit.render.ModelRaycaster`'s (one prebuilt scene
    per model, the rays move, not the mesh), in the window
    :func:`posekit.render.projected_window` gives. Each pose is rendered once
    and kept as a distance-image crop until :meth:`new_image`; the test depth
    converts to a distance image once per image.

    Args:
        models: the evaluation models by obj_id (``BopDataset.models_eval()``).
    """

    def __init__(self, models: Mapping[int, ObjectModel]) -> None:
        self.models = dict(models)
        self._raycaster = ModelRaycaster({obj_id: m.mesh for obj_id, m in self.models.items()})
        self._cache: dict[tuple, tuple[Window, np.ndarray] | None] = {}
        self.camera: CameraIntrinsics | None = None
        self.dist_test: np.ndarray | None = None

    @property
    def renders(self) -> int:
        """How many poses were rendered so far."""
        return self._raycaster.renders

    def new_image(self, depth_test: np.ndarray, camera: CameraIntrinsics) -> None:
        """Start an image: its (H, W) depth in mm (0 = missing) and camera."""
        self.camera = camera
        self.dist_test = np.asarray(depth_test, dtype=np.float64) * distance_factor(camera)
        self._cache.clear()

    def _render(self, key: tuple, obj_id: int, pose: Pose) -> tuple[Window, np.ndarray] | None:
        """(window, distance crop) of the model at ``pose``; None if it covers no pixel."""
        if key not in self._cache:
            window = self._raycaster.window(obj_id, pose, self.camera)
            entry = None
            if window is not None:
                depth = self._raycaster.depth(obj_id, pose, self.camera, window)
                crop = depth.astype(np.float64) * distance_factor(self.camera, window)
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

