"""The ``featurepoint`` verifier: pick, among a symmetric shape's poses, the one its texture supports.

Depth-only PPF voting finds a can's pose only up to its rotation about the
axis (and its flip). For each hypothesis of an object with geometric
symmetries, the textured model is rendered in colour at its symmetric poses
(``pose @ S`` for each symmetry ``S``: the same silhouette and depth, another
part of the label in front), feature points of each render and of the scene
crop are matched with Lowe's ratio test, and the symmetric pose under which
the most matches are geometrically consistent is kept.

The geometric check uses what the render knows: a rendered keypoint's model
point (from the render's depth). A match is consistent with candidate ``S_j``
when that model point, at ``pose @ S_j``, projects within a few pixels of the
scene keypoint. That is stricter than a homography (a curved label has none)
and lets one render score a whole cell of nearby symmetric poses, so only
``max_symmetries`` representatives are rendered (one batched ray cast) while
every symmetry of the list is scored.

Hypotheses pass unchanged when the object has no symmetry (geometric_symmetries
None is filled by :func:`posekit.symmetry_detect.find_symmetries` from the mesh),
no texture or vertex colours, too few keypoints in its renders, or when no
symmetric pose beats the input by ``min_margin`` consistent matches. The score
is the input's: the resolver changes which equivalent pose is reported, not how
likely the detection is.
"""
from __future__ import annotations

import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from posekit.datasets.bop import GEOMETRIC_STEP
from posekit.errors import PluginError
from posekit.interfaces import SymmetryResolver
from posekit.render import projected_window
from posekit.types import Frame, ObjectModel, Pose, PoseHypothesis

from .defaults import FEATUREPOINT_DEFAULTS
from .features import FEATURE_DETECTORS, detect_features, make_detector, ratio_matches
from .raycast import BatchRender, TexturedRaycaster, pixel_grid
from .symmetry_search import CandidateSet, consistent_counts

__all__ = ["FeaturePointResolver"]


@dataclass
class _ObjectPrep:
    """Per-object work, done once: the candidate symmetries and the textured raycaster."""

    mesh: Any
    candidates: CandidateSet | None  # None: nothing to resolve
    raycaster: TexturedRaycaster | None
    reason: str = ""


@dataclass
class _View:
    """The crop a hypothesis is checked in."""

    window: tuple[int, int, int, int]  # (x0, y0, x1, y1) in the image, exclusive ends
    u: np.ndarray  # (h, w) image x of each crop pixel
    v: np.ndarray  # (h, w) image y
    rgb: np.ndarray  # (h, w, 3) uint8 scene crop
    region: np.ndarray | None  # (h, w) bool visible object (the detection's mask), None: the silhouette

    def to_image(self, pts: np.ndarray) -> np.ndarray:
        """(N, 2) crop pixels -> image pixels."""
        x0, y0, x1, y1 = self.window
        h, w = self.u.shape
        sx, sy = (x1 - x0) / w, (y1 - y0) / h
        return np.column_stack([x0 + (pts[:, 0] + 0.5) * sx - 0.5, y0 + (pts[:, 1] + 0.5) * sy - 0.5])


class FeaturePointResolver(SymmetryResolver):
    """Resolves texture-broken geometric symmetries by feature-point matching against renders.

    Parameters (``self.params``, defaults in :data:`FEATUREPOINT_DEFAULTS`): detector,
    ratio, min_matches, min_margin, max_symmetries, reproj_tol_px, reproj_tol,
    crop_margin, max_crop, border_px, max_features, symmetry_tolerance.
    """

    name = "featurepoint"

    def __init__(self, **params: Any) -> None:
        super().__init__(**{**FEATUREPOINT_DEFAULTS, **params})
        p = self.params
        if str(p["detector"]).lower() not in FEATURE_DETECTORS:
            raise PluginError(f"featurepoint verifier: detector {p['detector']!r}: use one of "
                              f"{', '.join(FEATURE_DETECTORS)}")
        if not 0.0 < float(p["ratio"]) <= 1.0:
            raise PluginError(f"featurepoint verifier: ratio {p['ratio']} must be in (0, 1]")
        for key in ("min_matches", "max_symmetries", "max_crop"):
            if int(p[key]) < 1:
                raise PluginError(f"featurepoint verifier: {key} {p[key]} must be at least 1")
        self._detector, self._binary = make_detector(str(p["detector"]), int(p["max_features"]),
                                                     float(p["sift_contrast"]))
        self._objects: dict[int, _ObjectPrep] = {}
        #: Counts of what happened to hypotheses ("changed", "kept", "no symmetry", ...).
        self.stats: Counter = Counter()
        #: Seconds per stage (prep, render, features, match), summed over calls.
        self.timings: Counter = Counter()

    def setup(self, split) -> None:
        """Prepare every object of the split (symmetries, raycaster) before the first frame."""
        for model in split.models.values():
            self._prep(model)

    def resolve(self, frame: Frame, hypotheses: Sequence[PoseHypothesis],
                models: Mapping[int, ObjectModel]) -> list[PoseHypothesis]:
        scene_cache: dict[Any, tuple[np.ndarray, np.ndarray | None]] = {}
        out = []
        for hyp in hypotheses:
            model = models.get(hyp.obj_id)
            out.append(hyp if model is None else self._resolve_one(frame, hyp, model, scene_cache))
        return out

    # -- per object -----------------------------------------------------------------
    def _prep(self, model: ObjectModel) -> _ObjectPrep:
        prep = self._objects.get(model.obj_id)
        if prep is not None and prep.mesh is model.mesh:
            return prep
        t0 = time.perf_counter()
        syms = model.geometric_symmetries
        if syms is None:
            from posekit.symmetry_detect import find_symmetries

            found = find_symmetries(model.mesh.vertices, model.mesh.faces, diameter=model.diameter,
                                    tolerance=float(self.params["symmetry_tolerance"]))
            syms = found.transforms(GEOMETRIC_STEP)
        if len(syms) <= 1:
            prep = _ObjectPrep(model.mesh, None, None, "no symmetry")
        elif not model.mesh.is_textured:
            prep = _ObjectPrep(model.mesh, None, None, "no texture")
        else:
            cands = CandidateSet.build(syms, int(self.params["max_symmetries"]), model.diameter / 2.0)
            prep = _ObjectPrep(model.mesh, cands, TexturedRaycaster(model.mesh))
        self._objects[model.obj_id] = prep
        self.timings["prep"] += time.perf_counter() - t0
        return prep

    # -- per hypothesis ---------------------------------------------------------------
    def _resolve_one(self, frame: Frame, hyp: PoseHypothesis, model: ObjectModel,
                     scene_cache: dict) -> PoseHypothesis:
        prep = self._prep(model)
        if prep.candidates is None:
            self.stats[prep.reason] += 1
            return hyp
        view = self._view(frame, hyp, model)
        if view is None:
            self.stats["outside the image"] += 1
            return hyp
        cands = prep.candidates
        t0 = time.perf_counter()
        poses = hyp.pose.matrix[None] @ cands.transforms[cands.reps]
        renders = prep.raycaster.render(frame.camera.fx, frame.camera.fy, frame.camera.cx, frame.camera.cy,
                                        view.u, view.v, poses)
        self.timings["render"] += time.perf_counter() - t0
        if view.region is None:
            view.region = renders.hit[0]  # full-scene hypotheses: the projected silhouette
        best, counts = self._score(frame, hyp, model, view, renders, cands, scene_cache)
        if best is None:
            return hyp
        need = max(int(self.params["min_matches"]), counts[0] + int(self.params["min_margin"]))
        if best == 0 or counts[best] < need:
            self.stats["kept"] += 1
            return hyp
        self.stats["changed"] += 1
        pose = Pose.from_matrix(hyp.pose.matrix @ cands.transforms[best])
        return PoseHypothesis(hyp.obj_id, pose, hyp.score, hyp.detection)

    def _view(self, frame: Frame, hyp: PoseHypothesis, model: ObjectModel) -> _View | None:
        cam = frame.camera
        win = projected_window(model.mesh.vertices, hyp.pose, cam)
        if win is None:
            return None
        m = int(self.params["crop_margin"])
        x0, y0 = max(0, win[0] - m), max(0, win[1] - m)
        x1, y1 = min(cam.width, win[2] + m), min(cam.height, win[3] + m)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        scale = min(1.0, int(self.params["max_crop"]) / max(x1 - x0, y1 - y0))
        u, v = pixel_grid(x0, y0, x1, y1, scale)
        h, w = u.shape
        rgb = frame.rgb[y0:y1, x0:x1]
        if (h, w) != rgb.shape[:2]:
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        region = None
        if hyp.detection is not None:
            mask = hyp.detection.mask[y0:y1, x0:x1].astype(np.uint8)
            mask = cv2.dilate(mask, np.ones((5, 5), np.uint8))
            region = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST) > 0
        return _View((x0, y0, x1, y1), u, v, np.ascontiguousarray(rgb), region)

    def _scene_features(self, view: _View, hyp: PoseHypothesis, scene_cache: dict):
        key = (id(hyp.detection), view.window, view.u.shape) if hyp.detection is not None else None
        if key is not None and key in scene_cache:
            return scene_cache[key]
        gray = cv2.cvtColor(view.rgb, cv2.COLOR_RGB2GRAY)
        feats = detect_features(self._detector, gray, view.region)
        if key is not None:
            scene_cache[key] = feats
        return feats

    def _render_features(self, view: _View, renders: BatchRender, r: int):
        """Keypoints of render ``r`` composited over the scene crop, inside the visible region."""
        hit = renders.hit[r] & view.region
        rgb = renders.rgb[r]
        if float(self.params["render_blur"]) > 0:  # the camera's blur; also anti-aliases the point-sampled render
            rgb = cv2.GaussianBlur(rgb, (0, 0), float(self.params["render_blur"]))
        img = np.where(hit[..., None], rgb, view.rgb)
        gray = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
        b = int(self.params["border_px"])
        inner = cv2.erode(hit.astype(np.uint8), np.ones((2 * b + 1, 2 * b + 1), np.uint8)) > 0 if b > 0 else hit
        return detect_features(self._detector, gray, inner)

    def _score(self, frame: Frame, hyp: PoseHypothesis, model: ObjectModel, view: _View,
               renders: BatchRender, cands: CandidateSet, scene_cache: dict) -> tuple[int | None, np.ndarray]:
        """The best candidate index (None: too little texture to decide) and every candidate's count."""
        t0 = time.perf_counter()
        scene_pts, scene_desc = self._scene_features(view, hyp, scene_cache)
        rendered = [self._render_features(view, renders, r) for r in range(len(cands.reps))]
        self.timings["features"] += time.perf_counter() - t0
        min_matches = int(self.params["min_matches"])
        if scene_desc is None or len(scene_pts) < min_matches or max(len(p) for p, _ in rendered) < min_matches:
            self.stats["too few keypoints"] += 1
            return None, np.zeros(len(cands.transforms), np.int64)
        t0 = time.perf_counter()
        scene_img = view.to_image(scene_pts)
        z = max(float(hyp.pose.t[2]), 1.0)
        tol = max(float(self.params["reproj_tol_px"]),
                  float(self.params["reproj_tol"]) * frame.camera.fx * model.diameter / z)
        counts = np.zeros(len(cands.transforms), np.int64)
        h, w = view.u.shape
        for r, (pts, desc) in enumerate(rendered):
            iq, it = ratio_matches(desc, scene_desc, float(self.params["ratio"]), self._binary)
            if len(iq) == 0:
                continue
            xi = np.clip(np.round(pts[iq, 0]).astype(int), 0, w - 1)
            yi = np.clip(np.round(pts[iq, 1]).astype(int), 0, h - 1)
            on = renders.hit[r, yi, xi]
            members = cands.members(r)
            counts[members] = consistent_counts(hyp.pose.matrix, cands.transforms[members],
                                                renders.points[r, yi[on], xi[on]].astype(np.float64),
                                                scene_img[it[on]], it[on], frame.camera.K, tol)
        self.timings["match"] += time.perf_counter() - t0
        return int(np.argmax(counts)), counts
