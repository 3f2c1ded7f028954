"""A class-agnostic detector from depth alone.

It fits the dominant plane (the table) with RANSAC, takes the pixels that
stand more than ``min_height_mm`` in front of it, splits them into connected
blobs, and reports every blob as an instance of one object id. Good enough
for single-object scenes (TUD-L-like); a template for real detectors.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

import posekit
from posekit.types import Detection, Frame


class DepthBlobDetector(posekit.Detector):
    name = "depth-blobs"

    def setup(self, split) -> None:
        if not self.params["obj_id"]:
            self.params["obj_id"] = int(split.obj_ids[0])

    def detect(self, frame: Frame) -> list[Detection]:
        obj_id = int(self.params["obj_id"])
        if obj_id <= 0:
            raise posekit.PluginError("depth-blobs: set obj_id (or run it on a dataset split)")
        points = frame.camera.backproject(frame.depth)
        valid = frame.depth > 0
        if valid.sum() < 3:
            return []
        height = self._height_above_plane(points, valid)
        fg = valid & (height > self.params["min_height_mm"])
        labels, n = ndimage.label(ndimage.binary_opening(fg, iterations=2))
        if n == 0:
            return []
        areas = np.bincount(labels.ravel(), minlength=n + 1)[1:]
        keep = np.flatnonzero(areas >= self.params["min_area_px"]) + 1
        dets = []
        for label in keep:
            mask = labels == label
            area = float(areas[label - 1])
            dets.append(Detection.from_mask(obj_id, area / (area + self.params["min_area_px"]), mask))
        return sorted(dets, key=lambda d: -d.score)

    def _height_above_plane(self, points: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Signed distance (mm) towards the camera from the RANSAC plane, per pixel."""
        rng = np.random.default_rng(self.params["seed"])
        pts = points[valid].astype(np.float64)
        sample = pts[rng.choice(len(pts), size=(256, 3))]            # 256 candidate planes
        normal = np.cross(sample[:, 1] - sample[:, 0], sample[:, 2] - sample[:, 0])
        norm = np.linalg.norm(normal, axis=1, keepdims=True)
        ok = norm[:, 0] > 1e-9
        normal, sample = normal[ok] / norm[ok], sample[ok]
        if len(normal) == 0:
            return np.zeros(valid.shape)
        normal *= -np.sign(normal[:, 2:3] + 1e-12)                    # face the camera (-z)
        offset = -(normal * sample[:, 0]).sum(1)
        probe = pts[rng.choice(len(pts), size=min(len(pts), 4000), replace=False)]
        inliers = (np.abs(probe @ normal.T + offset) < 5.0).sum(0)
        best = int(np.argmax(inliers))
        return points @ normal[best] + offset[best]
