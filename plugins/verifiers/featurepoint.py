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

With ``views`` > 0 (the default) even those renders are mostly spared: a
keypoint database of the textured model, built once per object from ``views``
viewpoints (:mod:`.views`, cached on disk), ranks every symmetric pose from
the scene crop's keypoints alone, and only the ``shortlist`` best of them and
the input pose are rendered and scored as above (3 renders instead of ~30 per
hypothesis). Objects with no more symmetric poses than that are rendered as before.

Only symmetries the texture breaks are candidates: geometric ones that differ
by one of the evaluation's (texture-aware) symmetries look the same and count once.
Hypotheses pass unchanged when the object has no symmetry (geometric_symmetries
None is filled by :func:`posekit.symmetry_detect.find_symmetries` from the mesh),
none that its texture breaks, no texture or vertex colours, too few keypoints in its renders, or when no
symmetric pose beats the input by ``min_margin`` consistent matches. The score
is the input's: the verifier changes which equivalent pose is reported, not how
likely the detection is.
"""
from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from posekit.datasets.bop import GEOMETRIC_STEP
from posekit.interfaces import Verifier
from posekit.render import projected_window
from posekit.types import Frame, ObjectModel, Pose, PoseHypothesis

from .defaults import FEATUREPOINT_PARAMS
from .evidence import Crop, EvidenceScorer
from .features import Features, make_detector
from .raycast import TexturedRaycaster, compiled_pass, pixel_grid
from .symmetry_search import CandidateSet, distinct_modulo, transform_distance
from .views import ViewDatabase

__all__ = ["FeaturePointVerifier"]

#: The clock of :attr:`FeaturePointVerifier.timings` (a profiler may set ``time.process_time``).
CLOCK = time.perf_counter


@dataclass
class _ObjectPrep:
    """Per-object work, done once: the candidate symmetries and the textured raycaster."""

    mesh: Any
    candidates: CandidateSet | None  # None: nothing to resolve
    raycaster: TexturedRaycaster | None
    reason: str = ""
    views: ViewDatabase | None = None  # the keypoint database, when ``views`` > 0


@dataclass
class _Context:
    """One hypothesis being resolved."""

    frame: Frame
    hyp: PoseHypothesis
    crop: Crop
    scene: Features
    raycaster: TexturedRaycaster
    tol: float  # reprojection tolerance, image pixels


class FeaturePointVerifier(Verifier):
    """Resolves texture-broken geometric symmetries by feature-point matching against renders.

    Parameters (``self.params``; types, ranges and meanings in
    ``posekit.plugins.verifiers.defaults.FEATUREPOINT_PARAMS``): detector, matching,
    ratio, guided_ratio, min_matches, min_margin, max_symmetries, max_per_object, verify_per_instance, views,
    shortlist, climb, refine,
    reproj_tol_px, reproj_tol, crop_margin, max_crop, border_px, support, max_features,
    sift_contrast, render_blur, symmetry_tolerance, threads.
    """

    name = "featurepoint"
    params_spec = FEATUREPOINT_PARAMS

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        p = self.params
        detector, binary = make_detector(str(p["detector"]), int(p["max_features"]), float(p["sift_contrast"]))
        self._scorer = EvidenceScorer(detector, binary, ratio=float(p["ratio"]), guided_ratio=float(p["guided_ratio"]),
                                      matching=str(p["matching"]), border_px=int(p["border_px"]),
                                      support=float(p["support"]), render_blur=float(p["render_blur"]))
        self._lock = threading.Lock()
        self._local = threading.local()  # a scorer (and OpenCV detector) per worker thread
        self._objects: dict[int, _ObjectPrep] = {}
        #: Counts of what happened to hypotheses ("changed", "kept", "no symmetry", ...).
        self.stats: Counter = Counter()
        #: Seconds per stage (prep, render, evidence), summed over calls.
        self.timings: Counter = Counter()

    def setup(self, split) -> None:
        """Prepare every object of the split (symmetries, raycaster) before the first frame."""
        for model in split.models.values():
            self._prep(model)
        # The compiled passes the objects need are compiled (or loaded from numba's cache) now, not in the
        # first image's time: the shading of the renders, the keypoint database's scoring.
        preps = list(self._objects.values())
        for module, needed in (("_shade", any(p.raycaster is not None for p in preps)),
                               ("_views", any(p.views is not None for p in preps))):
            warm = compiled_pass(module, "warm") if needed else None
            if warm is not None:  # None: no numba here, the numpy paths run
                warm()

    def verify(self, frame: Frame, hypotheses: Sequence[PoseHypothesis],
               models: Mapping[int, ObjectModel]) -> list[PoseHypothesis]:
        scene_cache: dict[Any, Features] = {}
        chosen = self._chosen(frame, hypotheses)
        out = list(hypotheses)
        todo = []
        for i, hyp in enumerate(hypotheses):
            model = models.get(hyp.obj_id)
            if model is None or i not in chosen:
                if model is not None:
                    self._count("below the best of its object")
            else:
                todo.append((i, hyp, model))
        for i, resolved in zip((t[0] for t in todo), self._map(todo, frame, scene_cache)):
            out[i] = resolved
        return out

    def _chosen(self, frame: Frame, hypotheses: Sequence[PoseHypothesis]) -> set[int]:
        """Indices of the hypotheses to resolve: the best of each object, those the evaluation (and a user) keeps.

        Per object at most ``max_per_object``, and at most ``verify_per_instance`` x
        the frame's instance count of it (BOP 19 scores only the best ``inst_count``
        estimates per object); 0, or an object without a count, caps nothing.
        """
        limit = int(self.params["max_per_object"])
        caps = frame.instances.caps(int(self.params["verify_per_instance"]))
        if limit > 0:
            caps = {o: min(limit, caps.get(o, limit)) for o in {h.obj_id for h in hypotheses}}
        seen: Counter = Counter()
        chosen = set()
        for i in sorted(range(len(hypotheses)), key=lambda i: -hypotheses[i].score):
            seen[hypotheses[i].obj_id] += 1
            if seen[hypotheses[i].obj_id] <= caps.get(hypotheses[i].obj_id, len(hypotheses)):
                chosen.add(i)
        return chosen

    def _map(self, todo, frame: Frame, scene_cache: dict) -> list[PoseHypothesis]:
        """Resolve the hypotheses, side by side on ``threads`` threads (OpenCV and numpy release the GIL)."""
        threads = int(self.params["threads"])
        if threads == 0:
            import torch

            threads = torch.get_num_threads()
        threads = max(1, min(threads, len(todo)))
        if threads == 1:
            return [self._verify_one(frame, hyp, model, scene_cache) for _, hyp, model in todo]
        previous = cv2.getNumThreads()
        cv2.setNumThreads(1)  # one core per hypothesis, not nested thread pools
        try:
            with ThreadPoolExecutor(threads) as pool:
                return list(pool.map(lambda t: self._verify_one(frame, t[1], t[2], scene_cache), todo))
        finally:
            cv2.setNumThreads(previous)

    def _scorer_here(self) -> EvidenceScorer:
        """This thread's scorer: the verifier's own on the calling thread, a fresh one on a worker."""
        if threading.current_thread() is threading.main_thread():
            return self._scorer
        scorer = getattr(self._local, "scorer", None)
        if scorer is None:
            p = self.params
            detector, binary = make_detector(str(p["detector"]), int(p["max_features"]), float(p["sift_contrast"]))
            base = self._scorer
            scorer = EvidenceScorer(detector, binary, ratio=base.ratio, guided_ratio=base.guided_ratio,
                                    matching=base.matching, border_px=base.border_px, support=base.support,
                                    render_blur=base.render_blur)
            self._local.scorer = scorer
        return scorer

    def _count(self, what: str) -> None:
        with self._lock:
            self.stats[what] += 1

    def _time(self, stage: str, seconds: float) -> None:
        with self._lock:
            self.timings[stage] += seconds

    # -- per object -----------------------------------------------------------------
    def _prep(self, model: ObjectModel) -> _ObjectPrep:
        with self._lock:
            return self._prep_locked(model)

    def _prep_locked(self, model: ObjectModel) -> _ObjectPrep:
        prep = self._objects.get(model.obj_id)
        if prep is not None and prep.mesh is model.mesh:
            return prep
        t0 = CLOCK()
        syms = model.geometric_symmetries
        if syms is None:
            from posekit.symmetry_detect import find_symmetries

            found = find_symmetries(model.mesh.vertices, model.mesh.faces, diameter=model.diameter,
                                    tolerance=float(self.params["symmetry_tolerance"]))
            syms = found.transforms(GEOMETRIC_STEP)
        radius = model.diameter / 2.0
        n_geometric = len(syms)
        syms = syms[distinct_modulo(syms, model.symmetries, radius, float(self.params["symmetry_tolerance"]) *
                                    model.diameter)]
        if n_geometric <= 1:
            prep = _ObjectPrep(model.mesh, None, None, "no symmetry")
        elif len(syms) <= 1:  # every geometric symmetry is also the evaluation's: the texture keeps them
            prep = _ObjectPrep(model.mesh, None, None, "texture keeps the symmetries")
        elif not model.mesh.is_textured:
            prep = _ObjectPrep(model.mesh, None, None, "no texture")
        else:
            cands = CandidateSet.build(syms, int(self.params["max_symmetries"]), radius)
            raycaster = TexturedRaycaster(model.mesh)
            views = None
            p = self.params
            # A database pays only when it spares renders: not for a shortlist as long as the list itself.
            if int(p["views"]) > 0 and (int(p["shortlist"]) == 0 or len(cands.transforms) > int(p["shortlist"]) + 1):
                scorer = self._scorer_here()
                key = f"{p['detector']}:{type(scorer.detector).__name__}:{p['max_features']}:{p['sift_contrast']}"
                views = ViewDatabase.cached(raycaster, scorer, model.mesh, model.diameter, detector_key=key,
                                            views=int(p["views"]), size=int(p["max_crop"]))
            prep = _ObjectPrep(model.mesh, cands, raycaster, views=views)
        self._objects[model.obj_id] = prep
        self.timings["prep"] += CLOCK() - t0  # under the lock already
        return prep

    # -- per hypothesis ---------------------------------------------------------------
    def _verify_one(self, frame: Frame, hyp: PoseHypothesis, model: ObjectModel,
                    scene_cache: dict) -> PoseHypothesis:
        prep = self._prep(model)
        if prep.candidates is None:
            self._count(prep.reason)
            return hyp
        crop = self._crop(frame, hyp, model)
        if crop is None:
            self._count("outside the image")
            return hyp
        cam = frame.camera
        if crop.region is None:  # a full-scene hypothesis: its projected silhouette is the scene region
            crop.region = prep.raycaster.render(cam.fx, cam.fy, cam.cx, cam.cy, crop.u, crop.v,
                                                hyp.pose.matrix[None]).hit[0]
        ctx = _Context(frame, hyp, crop, self._scene_features(crop, hyp, scene_cache), prep.raycaster,
                       self._tolerance(frame, hyp, model))
        cands = prep.candidates
        hard, soft = np.zeros(len(cands.transforms), np.int64), np.zeros(len(cands.transforms))
        if prep.views is not None:
            if not self._score_by_views(ctx, cands, prep.views, hard, soft):
                self._count("too few keypoints")
                return hyp
            if not (self.params["fallback"] and self._keeps(cands, hard, soft)):
                return self._decide(hyp, cands, hard, soft)
            self._count("database undecided")
            hard[:], soft[:] = 0, 0.0
        # Stage 1: render the representatives; each scores every symmetry of its cell.
        if not self._score(ctx, cands, cands.reps, [cands.members(r) for r in range(len(cands.reps))], hard, soft,
                           describe_all=False):
            self._count("too few keypoints")
            return hyp
        # Stage 2: render every symmetry of the best cell and score it with its own render.
        best = int(np.argmax(soft))
        if self.params["refine"] and best != 0:
            members = cands.members(int(cands.cell[best]))
            members = members[~np.isin(members, cands.reps)]  # stage 1 scored the representative with its own render
            if len(members):
                self._score(ctx, cands, members, [np.array([j]) for j in members], hard, soft)
        return self._decide(hyp, cands, hard, soft)

    def _keeps(self, cands: CandidateSet, hard: np.ndarray, soft: np.ndarray) -> bool:
        """Whether :meth:`_decide` keeps the input pose.

        Moving within the identity's cell is a small correction; elsewhere it must beat the input clearly.
        """
        best = int(np.argmax(soft))
        margin = 0.0 if cands.cell[best] == 0 else float(self.params["min_margin"])
        return best == 0 or hard[best] < int(self.params["min_matches"]) or soft[best] < soft[0] + margin

    def _decide(self, hyp: PoseHypothesis, cands: CandidateSet, hard: np.ndarray, soft: np.ndarray) -> PoseHypothesis:
        """The best-supported symmetric pose, when it beats the input clearly enough; else the input."""
        if self._keeps(cands, hard, soft):
            self._count("kept")
            return hyp
        self._count("changed")
        pose = Pose.from_matrix(hyp.pose.matrix @ cands.transforms[int(np.argmax(soft))])
        return PoseHypothesis(hyp.obj_id, pose, hyp.score, hyp.detection)

    def _score_by_views(self, ctx: _Context, cands: CandidateSet, views: ViewDatabase, hard: np.ndarray,
                        soft: np.ndarray) -> bool:
        """Rank every symmetric pose by the keypoint database; then render the ``shortlist`` best, if any.

        Returns False when the scene crop has fewer than ``min_matches`` keypoints
        (or, with a shortlist, every render has).
        """
        if len(ctx.scene) < int(self.params["min_matches"]):
            return False
        cam, crop = ctx.frame.camera, ctx.crop
        t0 = CLOCK()
        h, s = views.score(ctx.scene, crop.to_image(ctx.scene.pts), ctx.hyp.pose.matrix, cands.transforms, cam.K,
                           ctx.tol, ratio=float(self.params["guided_ratio"]), binary=self._scorer.binary)
        self._time("views", CLOCK() - t0)
        n = int(self.params["shortlist"])
        if n == 0:
            hard[:], soft[:] = h, s
            return True
        picks = self._shortlist(cands, s, n)
        if len(picks) == 0 and not self.params["fallback"]:
            # Nothing to render but the input, which cannot beat itself: :meth:`_decide` keeps it either way.
            self._count("database: no other pose")
            return True
        ids = np.concatenate([[0], picks]).astype(np.int64)
        if not self._score(ctx, cands, ids, [np.array([j]) for j in ids], hard, soft):
            return False
        if self.params["climb"]:
            self._climb(ctx, cands, ids, hard, soft)
        return True

    def _climb(self, ctx: _Context, cands: CandidateSet, rendered: np.ndarray, hard: np.ndarray,
               soft: np.ndarray, steps: int = 3) -> None:
        """Render the two nearest symmetric poses of the best one so far, while one of them wins (``steps`` times).

        The database ranks poses only to within a few of the list's steps; the
        renders tell neighbours apart.
        """
        done = set(int(j) for j in rendered)
        for _ in range(steps):
            best = int(np.argmax(soft))
            if best == 0:
                return
            dist = transform_distance(cands.transforms[best][None], cands.transforms, cands.radius)[0]
            near = [int(j) for j in np.argsort(dist, kind="stable") if int(j) not in done][:2]
            if not near:
                return
            done.update(near)
            self._score(ctx, cands, np.array(near), [np.array([j]) for j in near], hard, soft)
            if int(np.argmax(soft)) == best:
                return

    @staticmethod
    def _shortlist(cands: CandidateSet, soft: np.ndarray, n: int) -> np.ndarray:
        """Up to ``n`` best-supported symmetric poses (not the input), each farther than the cells' spacing
        from the input and from those picked before (non-maximum suppression)."""
        picked: list[int] = []
        order = [int(j) for j in np.argsort(-soft, kind="stable") if j != 0 and soft[j] > 0]
        for j in order:
            if len(picked) == n:
                break
            others = cands.transforms[[0] + picked]
            if transform_distance(cands.transforms[j][None], others, cands.radius).min() > cands.spacing:
                picked.append(j)
        return np.array(picked, np.int64)

    def _tolerance(self, frame: Frame, hyp: PoseHypothesis, model: ObjectModel) -> float:
        """Reprojection tolerance in image pixels: a floor, or a fraction of the projected diameter."""
        z = max(float(hyp.pose.t[2]), 1.0)
        return max(float(self.params["reproj_tol_px"]),
                   float(self.params["reproj_tol"]) * frame.camera.fx * model.diameter / z)

    def _crop(self, frame: Frame, hyp: PoseHypothesis, model: ObjectModel) -> Crop | None:
        """The window around the model's projection (resized to ``max_crop``), its detection region."""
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
        rgb = np.ascontiguousarray(rgb)
        region = None
        if hyp.detection is not None:
            mask = cv2.dilate(hyp.detection.mask[y0:y1, x0:x1].astype(np.uint8), np.ones((5, 5), np.uint8))
            region = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST) > 0
        return Crop((x0, y0, x1, y1), u, v, rgb, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), region)

    def _scene_features(self, crop: Crop, hyp: PoseHypothesis, scene_cache: dict) -> Features:
        """Scene keypoints of the crop; cached per detection and window within one frame."""
        key = (id(hyp.detection), crop.window, crop.u.shape) if hyp.detection is not None else None
        if key is None or key not in scene_cache:
            t0 = CLOCK()
            feats = self._scorer_here().scene_features(crop)
            self._time("evidence", CLOCK() - t0)
            if key is None:
                return feats
            scene_cache[key] = feats
        return scene_cache[key]

    def _score(self, ctx: _Context, cands: CandidateSet, render_ids: np.ndarray,
               scored: Sequence[np.ndarray], hard: np.ndarray, soft: np.ndarray, describe_all: bool = True) -> bool:
        """Render ``cands.transforms[render_ids]`` in one batch; render k scores the symmetries ``scored[k]``."""
        cam, crop = ctx.frame.camera, ctx.crop
        t0 = CLOCK()
        scorer = self._scorer_here()
        renders = ctx.raycaster.render(cam.fx, cam.fy, cam.cx, cam.cy, crop.u, crop.v,
                                       ctx.hyp.pose.matrix[None] @ cands.transforms[render_ids],
                                       where=scorer.cast_area(crop))
        t1 = CLOCK()
        ok = scorer.score(crop, ctx.scene, renders, ctx.hyp.pose.matrix, cands.transforms, render_ids, scored,
                          cam.K, ctx.tol, int(self.params["min_matches"]), hard, soft, describe_all)
        self._time("render", t1 - t0)
        self._time("evidence", CLOCK() - t1)
        return ok
