"""Feature-point evidence for candidate symmetric poses: renders against the scene crop.

Every candidate pose ``pose @ S_j`` shows the same silhouette and depth; only
the texture in front differs. Two kinds of evidence, summed per candidate:

- ratio-test matches (``matching`` "ratio" or "both"): keypoints of a render
  matched to the scene's keypoints by Lowe's ratio test; a match counts for
  ``S_j`` when the rendered keypoint's model point, at ``pose @ S_j``, projects
  within ``tol`` pixels of its scene keypoint (:func:`consistent_counts`);
- guided matches ("guided" or "both"): a keypoint of one image counts for
  ``S_j`` when the other image, at the position ``S_j`` predicts for it, has a
  descriptor of the same keypoint shape that agrees with it (distance well
  under its median distance to the other image's keypoints). Both directions:
  render keypoints described in the scene, scene keypoints in the render. This
  does not need the two images to fire the same keypoints, which a synthetic
  render and a noisy, differently lit photo often do not.

Keypoints near the visible silhouette (closer than ``border_px`` or ``support``
times their size) are no evidence: the render is composited over the scene
crop, so their descriptors share the scene's background at the input pose only.

A render at ``S_r`` scores every ``S_j`` of its cell: the model points behind
its keypoints are known from its ray cast, so the predictions for ``S_j`` are
plain projections (and :func:`transfer` for scene keypoints).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .defaults import FEATUREPOINT_PARAMS
from .features import Features, agreement, describe_at, detect_features, distances, ratio_matches
from .raycast import BatchRender
from .symmetry_search import consistent_counts, project, transfer

__all__ = ["Crop", "EvidenceScorer", "MATCHING_MODES"]

#: Values of the ``matching`` parameter.
MATCHING_MODES = FEATUREPOINT_PARAMS["matching"].choices


@dataclass
class Crop:
    """The image window a hypothesis is checked in, possibly resized.

    Attributes:
        window: (x0, y0, x1, y1) in the image, exclusive ends.
        u, v: (h, w) image pixel coordinates of each crop pixel.
        rgb: (h, w, 3) uint8 scene crop; gray: (h, w) uint8.
        region: (h, w) bool, where the object is visible in the scene (detection mask or silhouette).
    """

    window: tuple[int, int, int, int]
    u: np.ndarray
    v: np.ndarray
    rgb: np.ndarray
    gray: np.ndarray
    region: np.ndarray | None

    @property
    def _step(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.window
        h, w = self.u.shape
        return (x1 - x0) / w, (y1 - y0) / h

    def to_image(self, pts: np.ndarray) -> np.ndarray:
        """(..., 2) crop pixels -> image pixels."""
        sx, sy = self._step
        return np.stack([self.window[0] + (pts[..., 0] + 0.5) * sx - 0.5,
                         self.window[1] + (pts[..., 1] + 0.5) * sy - 0.5], axis=-1)

    def to_crop(self, pts: np.ndarray) -> np.ndarray:
        """(..., 2) image pixels -> crop pixels."""
        sx, sy = self._step
        return np.stack([(pts[..., 0] - self.window[0] + 0.5) / sx - 0.5,
                         (pts[..., 1] - self.window[1] + 0.5) / sy - 0.5], axis=-1)

    def lookup(self, image: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Values of a crop-sized ``image`` (h, w, ...) at the nearest pixels of crop points (N, 2)."""
        h, w = self.u.shape
        xi = np.clip(np.round(pts[:, 0]).astype(np.int64), 0, w - 1)
        yi = np.clip(np.round(pts[:, 1]).astype(np.int64), 0, h - 1)
        return image[yi, xi]


def _median_to_others(desc: np.ndarray, binary: bool) -> np.ndarray:
    """(N,) each descriptor's median distance to the other N - 1 (its typical distance to unrelated ones)."""
    n = len(desc)
    if n < 2:
        return np.full(n, np.inf)
    d = distances(desc, desc, binary)
    # np.median of each row without its diagonal: what np.nanmedian gave with NaN there, a row at a time
    return np.median(d[~np.eye(n, dtype=bool)].reshape(n, n - 1), axis=1)


@dataclass
class _Rendered:
    """Keypoints of one render (composited over the scene crop) and its gray image."""

    feats: Features
    gray: np.ndarray
    points: np.ndarray  # (N, 3) model points (mm) behind the keypoints


class EvidenceScorer:
    """Scores candidate symmetric poses of one hypothesis from a batch of renders.

    Args:
        detector: OpenCV feature detector-descriptor; binary: Hamming descriptors.
        ratio: Lowe's ratio for ratio-test matches.
        guided_ratio: a guided match needs its descriptor distance under this times the median.
        matching: one of :data:`MATCHING_MODES`.
        border_px: keypoints this close (crop pixels) to the visible silhouette are not evidence.
        support: ... nor those closer than this times their size: their descriptors would see
            the background, which a render composited over the scene crop shares with the
            scene at the input pose only (a bias towards keeping the input).
        render_blur: Gaussian sigma (crop pixels) applied to renders, like a camera's blur.
    """

    def __init__(self, detector: Any, binary: bool, *, ratio: float, guided_ratio: float, matching: str,
                 border_px: int, support: float, render_blur: float) -> None:
        self.detector, self.binary = detector, binary
        self.ratio, self.guided_ratio, self.matching = ratio, guided_ratio, matching
        self.border_px, self.support, self.render_blur = border_px, support, render_blur

    @staticmethod
    def _inside(mask: np.ndarray) -> np.ndarray:
        """(h, w) float32 distance (crop pixels) from each pixel of ``mask`` to the nearest pixel outside it."""
        return cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)

    def _supported(self, crop: Crop, inside: np.ndarray, pts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
        """(N,) bool: keypoints at ``pts`` (N, 2) of ``sizes`` (N,) px whose descriptor support is on the object."""
        return crop.lookup(inside, pts) >= np.maximum(max(self.border_px, 1), self.support * sizes)

    def cast_area(self, crop: Crop) -> np.ndarray | None:
        """(h, w) bool: the crop pixels whose render :meth:`score` reads; None: all of them.

        The detection region, grown by the render blur's reach and one pixel for
        rounding: a render is read only where it covers the region (keypoints, their
        model points, the silhouette), and blurred from its neighbours there.
        """
        if crop.region is None:
            return None
        reach = int(np.ceil(3.0 * self.render_blur)) + 1
        kernel = np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)
        return cv2.dilate(crop.region.astype(np.uint8), kernel) > 0

    def scene_features(self, crop: Crop) -> Features:
        return detect_features(self.detector, crop.gray, crop.region)

    def render_keypoints(self, crop: Crop, renders: BatchRender, k: int) -> _Rendered:
        """Keypoints of render k composited over the scene crop, away from its silhouette, with their model points."""
        hit = renders.hit[k] & crop.region
        rgb = renders.rgb[k]
        if self.render_blur > 0:
            rgb = cv2.GaussianBlur(rgb, (0, 0), self.render_blur)
        gray = cv2.cvtColor(np.ascontiguousarray(np.where(hit[..., None], rgb, crop.rgb)), cv2.COLOR_RGB2GRAY)
        inside = self._inside(hit)
        feats = detect_features(self.detector, gray, inside >= max(self.border_px, 1))
        feats = feats.subset(self._supported(crop, inside, feats.pts, feats.shape[:, 0]))
        return _Rendered(feats, gray, crop.lookup(renders.points[k], feats.pts).astype(np.float64))

    def score(self, crop: Crop, scene: Features, renders: BatchRender, pose: np.ndarray, transforms: np.ndarray,
              render_ids: np.ndarray, scored: Sequence[np.ndarray], K: np.ndarray, tol: float, min_keypoints: int,
              hard: np.ndarray, soft: np.ndarray, describe_all: bool = True) -> bool:
        """Score ``transforms[scored[k]]`` with render k (rendered at ``transforms[render_ids[k]]``).

        Overwrites ``hard`` (matches) and ``soft`` (weighted matches) at the scored indices.
        ``describe_all`` False: scene keypoints are described in render k only where its own
        transform predicts them (the costliest evidence, one SIFT descriptor per keypoint and
        candidate); the other candidates of ``scored[k]`` get the other two kinds.
        Returns False, scoring nothing, when the scene or every render has fewer than
        ``min_keypoints`` keypoints.
        """
        rendered = [self.render_keypoints(crop, renders, k) for k in range(len(render_ids))]
        if len(scene) < min_keypoints or max(len(r.feats) for r in rendered) < min_keypoints:
            return False
        for js in scored:
            hard[js], soft[js] = 0, 0.0
        scene_img = crop.to_image(scene.pts)
        scene_cam = self._camera_points(crop, renders, scene_img, K)
        inside = self._inside(renders.hit[0] & crop.region)  # every candidate has this silhouette
        scene_ref = _median_to_others(scene.desc, self.binary)
        requests = []
        for k, rend in enumerate(rendered):
            js = np.asarray(scored[k])
            if len(rend.feats) == 0 or len(js) == 0:
                continue
            d = distances(rend.feats.desc, scene.desc, self.binary)
            if self.matching in ("ratio", "both"):
                iq, it = ratio_matches(d, self.ratio)
                h, s = consistent_counts(pose, transforms[js], rend.points[iq], scene_img[it], it, K, tol)
                hard[js] += h
                soft[js] += s
            if self.matching in ("guided", "both"):
                own = js if describe_all else js[js == render_ids[k]]
                if len(own):
                    w = self._scene_in_render(crop, rend, scene, scene_cam, scene_ref, inside, pose, transforms[own],
                                              transforms[render_ids[k]], K)
                    hard[own] += (w > 0).sum(axis=1)
                    soft[own] += w.sum(axis=1)
                requests.append(self._render_in_scene_request(crop, rend, d, inside, pose, transforms[js], js, K))
        if requests:
            self._render_in_scene(crop, requests, hard, soft)
        return True

    def _camera_points(self, crop: Crop, renders: BatchRender, scene_img: np.ndarray, K: np.ndarray) -> np.ndarray:
        """(N, 3) camera points (mm) of scene keypoints on the model's silhouette, NaN elsewhere."""
        z = crop.lookup(renders.depth[0], crop.to_crop(scene_img)).astype(np.float64)
        rays = np.column_stack([(scene_img[:, 0] - K[0, 2]) / K[0, 0], (scene_img[:, 1] - K[1, 2]) / K[1, 1],
                                np.ones(len(scene_img))])
        return np.where((z > 0)[:, None], rays * z[:, None], np.nan)

    def _scene_in_render(self, crop: Crop, rend: _Rendered, scene: Features, scene_cam: np.ndarray, ref: np.ndarray,
                         inside: np.ndarray, pose: np.ndarray, sources: np.ndarray, target: np.ndarray,
                         K: np.ndarray) -> np.ndarray:
        """(J, Ns) agreement of each scene keypoint with this render where candidate j predicts it."""
        J, n = len(sources), len(scene)
        out = np.zeros((J, n))
        ok = np.isfinite(scene_cam[:, 0]) & self._supported(crop, inside, scene.pts, scene.shape[:, 0])
        if not ok.any():
            return out
        pix = crop.to_crop(transfer(pose, sources, target, scene_cam[ok], K)).reshape(-1, 2)
        shape = np.tile(scene.shape[ok], (J, 1))
        # Only positions whose descriptor support lies on the render's object can agree:
        # the others are not described at all.
        sup = np.flatnonzero(self._supported(crop, inside, pix, shape[:, 0]))
        if len(sup) == 0:
            return out
        desc, got = describe_at(self.detector, rend.gray, pix[sup], shape[sup])
        if desc.shape[1] == 0:
            return out
        w = np.zeros(len(pix))
        w[sup] = agreement(np.tile(scene.desc[ok], (J, 1))[sup], desc, np.tile(ref[ok], J)[sup], self.guided_ratio,
                           self.binary) * got
        out[:, ok] = w.reshape(J, -1)
        return out

    def _render_in_scene_request(self, crop: Crop, rend: _Rendered, d: np.ndarray, inside: np.ndarray,
                                 pose: np.ndarray, sources: np.ndarray, js: np.ndarray, K: np.ndarray) -> tuple:
        """Where each candidate predicts this render's keypoints in the scene (described later, in one batch)."""
        J, n = len(sources), len(rend.feats)
        uv, _ = project(pose[None] @ sources, rend.points, K)
        pix = crop.to_crop(uv).reshape(-1, 2)
        shape = np.tile(rend.feats.shape, (J, 1))
        return (np.repeat(js, n), pix, shape, np.tile(rend.feats.desc, (J, 1)),
                np.tile(np.median(d, axis=1), J), self._supported(crop, inside, pix, shape[:, 0]))

    def _render_in_scene(self, crop: Crop, requests: list[tuple], hard: np.ndarray, soft: np.ndarray) -> None:
        """Describe every requested scene position at once (one pyramid) and add the agreements."""
        idx, pix, shape, own, ref, inside = (np.concatenate(parts) for parts in zip(*requests))
        sel = np.flatnonzero(inside)  # positions off the object cannot agree: not described
        if len(sel) == 0:
            return
        idx, pix, shape, own, ref = idx[sel], pix[sel], shape[sel], own[sel], ref[sel]
        desc, got = describe_at(self.detector, crop.gray, pix, shape)
        if desc.shape[1] == 0:
            return
        w = agreement(own, desc, ref, self.guided_ratio, self.binary) * got
        np.add.at(soft, idx, w)
        np.add.at(hard, idx, (w > 0).astype(hard.dtype))
