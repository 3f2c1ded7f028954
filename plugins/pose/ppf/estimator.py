"""The ``ppf-full`` and ``ppf-masked`` pose estimators: one implementation.

``ppf-full`` is the baseline: for every target object it votes with reference
points spread over the whole scene. ``ppf-masked`` (the hybrid's second stage)
votes only with points inside each detection's (slightly dilated) mask, for
that detection's object. Both refine the best clusters with point-to-plane
ICP and score them against the depth image; the same code with different
defaults (see defaults.py).

The searches of one image (one per target object, or per detection) are
independent: with ``threads`` > 1 they run side by side in a thread pool, the
torch operations of each on one thread, so a run that processes one image at
a time still uses every core.
"""
from __future__ import annotations

import math
import threading
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from posekit.interfaces import PoseEstimator
from posekit.render import ModelRaycaster
from posekit.types import Detection, Frame, ObjectModel, Pose, PoseHypothesis

from .clustering import cluster_arrays, symmetric_distance
from .defaults import DEFAULTS_FULL, DEFAULTS_MASKED, PARAMS_FULL, PARAMS_MASKED
from .features import dot3
from .kernels import use_kernels, warm_kernels
from .model import PPFModel, PPFParams, voxel_downsample_index
from .neighbours import GridStack
from .refine import consistency_scores, icp_batch, render_scores
from .scene import SceneCloud, dominant_plane, organised_cloud
from .voting import vote

__all__ = ["PPFVoting", "PPFFull", "PPFMasked", "DEFAULTS_FULL", "DEFAULTS_MASKED", "search_caps", "penalise_rivals",
           "select_detections", "label_alternatives"]

#: The clock of the stage timings (:attr:`PPFVoting.timings`); a profiler may set ``time.process_time``
#: to count CPU seconds, which other processes on a busy machine do not inflate.
CLOCK = time.perf_counter


class _Clock:
    """Per-stage seconds of one search, added to a Counter; CUDA is synchronised at each lap."""

    def __init__(self, timings: Counter, device: torch.device) -> None:
        self.timings, self.cuda = timings, device.type == "cuda"
        self.t = CLOCK()

    def __call__(self, stage: str) -> None:
        if self.cuda:
            torch.cuda.synchronize()
        now = CLOCK()
        self.timings[stage] += now - self.t
        self.t = now


@dataclass
class _Scene:
    """What every search of one image shares: the depth, the cloud and its valid points."""

    frame: Frame
    depth: torch.Tensor  # (H, W) mm
    cloud: SceneCloud
    pts: torch.Tensor  # (N, 3) valid points of the cloud (mm)
    nrm: torch.Tensor  # (N, 3)


@dataclass
class _Candidates:
    """One search's best clusters, on their way through ICP to the final scores."""

    frame: Frame
    model: PPFModel
    det: Detection | None
    R: torch.Tensor  # (k, 3, 3) float64
    t: torch.Tensor  # (k, 3)
    votes: torch.Tensor  # (k,) float64, the clusters' votes
    sparse: tuple[torch.Tensor, torch.Tensor]  # voting samples (points, normals)
    dense: tuple[torch.Tensor, torch.Tensor]  # the search's valid points
    key: int = 0  # the search's number in its image: seeds its ICP samples, whatever else shares the batch
    mask_box: tuple[int, int, int, int] | None = None  # (x0, y0, x1, y1) of the detection mask's pixels


class _Posed:
    """R and t of a candidate pose, for the final scores: what they read of a :class:`Pose`, without its checks."""

    __slots__ = ("R", "t")

    def __init__(self, R: np.ndarray, t: np.ndarray) -> None:
        self.R, self.t = R, t


class _Region:
    """A detection mask with its tight pixel bounds and area: exact mask IoUs, read inside the bounds' overlap."""

    def __init__(self, mask: np.ndarray) -> None:
        self.mask = np.asarray(mask, bool)
        rows = np.flatnonzero(self.mask.any(axis=1))
        if len(rows) == 0:
            self.bounds, self.area = None, 0
            return
        cols = np.flatnonzero(self.mask.any(axis=0))
        self.bounds = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
        self.area = int(self.mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].sum())

    def iou(self, other: _Region) -> float:
        if self.bounds is None or other.bounds is None:
            return 0.0
        (a0, a1, b0, b1), (c0, c1, d0, d1) = self.bounds, other.bounds
        y0, y1, x0, x1 = max(a0, c0), min(a1, c1), max(b0, d0), min(b1, d1)
        if y0 >= y1 or x0 >= x1:
            return 0.0
        inter = int(np.logical_and(self.mask[y0:y1, x0:x1], other.mask[y0:y1, x0:x1]).sum())
        return inter / (self.area + other.area - inter)


def _region(det: Detection, regions: dict[int, _Region]) -> _Region:
    """``det``'s region, from ``regions`` (keyed by detection id, filled here): each mask is scanned once.

    A cache lives for one image, while the detections it names are alive.
    """
    region = regions.get(id(det))
    if region is None:
        region = regions[id(det)] = _Region(det.mask)
    return region


def select_detections(detections: Sequence[Detection], min_score: float, nms_iou: float,
                      max_count: int = 0, per_object: Mapping[int, int] | None = None,
                      regions: dict[int, _Region] | None = None) -> list[Detection]:
    """The detections worth a pose search: above ``min_score``, one per overlapping group of one object.

    Greedy non-maximum suppression by mask IoU among detections of the same
    object: a detection whose mask overlaps a better-scored one of its object by
    more than ``nms_iou`` would only repeat that search. ``per_object`` (obj_id ->
    N) keeps the best N survivors of each object it names (others: no cap);
    ``max_count`` > 0 then keeps the best that many in all. Order: by score, best first.
    ``regions``: a cache of the detections' mask regions (see :func:`_region`).
    """
    kept: list[Detection] = []
    taken: Counter = Counter()
    regions = {} if regions is None else regions
    per_object = per_object or {}
    for det in sorted(detections, key=lambda d: -d.score):
        if det.score < min_score:
            break
        if det.obj_id in per_object and taken[det.obj_id] >= per_object[det.obj_id]:
            continue
        if nms_iou < 1.0:
            region = _region(det, regions)
            if any(k.obj_id == det.obj_id and _boxes_overlap(k.bbox_xywh, det.bbox_xywh)
                   and _region(k, regions).iou(region) > nms_iou for k in kept):
                continue
        kept.append(det)
        taken[det.obj_id] += 1
        if 0 < max_count <= len(kept):
            break
    return kept


def label_alternatives(detections: Sequence[Detection], obj_ids: Sequence[int], iou: float, factor: float,
                       counts: Mapping[int, int] | None = None,
                       regions: dict[int, _Region] | None = None) -> list[Detection]:
    """Copies of each detection for the objects that no detection of its region names.

    A detector that confuses look-alike parts often never gives a region its right
    label. Each detection's mask, box and ``factor`` times its score, once for every
    object of ``obj_ids`` that no detection overlapping it by more than ``iou`` (mask
    IoU; itself included) is labelled with. Searched like the detector's own, the
    copies let the depth decide, and :func:`penalise_rivals` ranks a region's labels
    by fit. ``counts`` (obj_id -> the image's instances, when known) limits the copies
    to the objects that fewer detections name than the image holds (an object
    detected as often as it is present needs no other region; one it does not list
    is not there). Order: the detections' order, then ``obj_ids``'. ``regions``: a
    cache of mask regions (see :func:`_region`); a copy shares its detection's.
    """
    regions = {} if regions is None else regions
    if counts:
        times = Counter(d.obj_id for d in detections)
        obj_ids = [o for o in obj_ids if times[o] < counts.get(o, 0)]
    out = []
    for det in detections:
        region = _region(det, regions)
        named = {o.obj_id for o in detections
                 if o is det or (_boxes_overlap(o.bbox_xywh, det.bbox_xywh) and region.iou(_region(o, regions)) > iou)}
        for obj in obj_ids:
            if obj not in named:
                copy = Detection(int(obj), det.score * factor, det.mask, det.bbox_xywh)
                regions[id(copy)] = region
                out.append(copy)
    return out


def search_caps(frame: Frame, per_instance: int) -> dict[int, int]:
    """Pose searches allowed per object: ``per_instance`` x the frame's instance count (BOP 19 counts only the
    best ``inst_count`` estimates per object); none when ``per_instance`` is 0 or the counts are unknown."""
    return frame.instances.caps(per_instance)


def penalise_rivals(hypotheses: Sequence[PoseHypothesis], iou: float, penalty: float,
                    regions: dict[int, _Region] | None = None) -> list[PoseHypothesis]:
    """Lower the score of a hypothesis that another object's hypothesis explains better, in the same region.

    One surface is one object. When the detector gives a region two labels (look-alike
    parts), both are searched; the pose stage then knows which model fits the depth
    better. A hypothesis whose detection mask overlaps another object's hypothesis's
    mask by more than ``iou`` (mask IoU), and whose fit (its score over its detection's
    score: the render score) is lower, gets its score times ``penalty``; it stays, for
    an object that has no other estimate. BOP 19 evaluates the best ``inst_count``
    estimates per object, so the better-fitting estimates of that object come first.
    Hypotheses without a detection are left alone. Order and poses are kept;
    ``penalty`` 1 changes nothing. ``regions``: a cache of the detections' mask regions
    (see :func:`_region`; several hypotheses may share a detection).
    """
    hyps = list(hypotheses)
    if penalty >= 1.0 or len(hyps) < 2:
        return hyps
    regions = {} if regions is None else regions
    fit = [h.score / h.detection.score if h.detection is not None and h.detection.score > 0 else h.score
           for h in hyps]
    out = []
    for i, h in enumerate(hyps):
        beaten = h.detection is not None and any(
            o.detection is not None and o.obj_id != h.obj_id and fit[j] > fit[i]
            and _region(h.detection, regions).iou(_region(o.detection, regions)) > iou
            for j, o in enumerate(hyps))
        out.append(PoseHypothesis(h.obj_id, h.pose, h.score * penalty, h.detection) if beaten else h)
    return out


def _boxes_overlap(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


class PPFVoting(PoseEstimator):
    """Point-pair-feature voting, over the whole scene or inside detection masks."""

    name = "ppf"
    params_spec = PARAMS_MASKED

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        p = self.params
        self.ppf_params = PPFParams(p["sample_step"], p["dist_step"], p["angle_step_deg"], int(p["alpha_bins"]),
                                    bool(p["spread"]), float(p["skip_planar_deg"]), int(p["max_model_points"]))
        self.device = torch.device(p["device"])
        self._models: dict[int, PPFModel] = {}
        self._meshes: dict[int, Any] = {}
        self._raycaster = ModelRaycaster()
        self._lock = threading.Lock()
        self._stacks: dict[tuple, GridStack] = {}  # stacked ICP grids per set of objects
        #: Seconds spent per stage (cloud, normals, sample, vote, peaks, cluster, score, icp, render),
        #: summed over calls (and over threads: with ``threads`` > 1 the sum exceeds the wall time).
        self.timings: Counter = Counter()

    @property
    def wants_detections(self) -> bool:
        """Whether the pipeline should run a detector before this estimator."""
        return bool(self.params["use_detections"])

    def setup(self, split) -> None:
        """Build (or load from cache) every object's description and raycaster before the first frame."""
        from tqdm import tqdm

        models = split.models
        for obj_id in tqdm(sorted(models), desc="PPF models", unit="obj", leave=False):
            self.model_for(models[obj_id])
            self._raycaster.warm(obj_id)
        if use_kernels(str(self.params["kernels"]), self.device):
            warm_kernels()  # compiled (or loaded from numba's cache) now, not inside the first image's time

    def export_state(self) -> dict[str, Any] | None:
        """The built model descriptions (on the CPU), for workers of a distributed run."""
        if not self._models:
            return None
        return {"params": self.ppf_params, "models": {k: m.to("cpu") for k, m in self._models.items()}}

    def import_state(self, state: dict[str, Any] | None) -> None:
        """Install :meth:`export_state`'s descriptions; :meth:`setup` then builds none of them.

        Descriptions built with other sampling parameters are ignored (rebuilt).
        """
        if not state or state.get("params") != self.ppf_params:
            return
        for obj_id, model in state["models"].items():
            self._models.setdefault(int(obj_id), model.to(self.device))

    def model_for(self, model: ObjectModel) -> PPFModel:
        """The (cached) description of ``model``; registers its mesh for rendering."""
        with self._lock:
            if model.obj_id not in self._meshes:
                self._meshes[model.obj_id] = model.mesh
                self._raycaster.add_mesh(model.obj_id, model.mesh)
            if model.obj_id not in self._models:
                self._models[model.obj_id] = PPFModel.build(model, self.ppf_params, device=str(self.device))
            return self._models[model.obj_id]

    def _threads(self, tasks: int) -> int:
        n = int(self.params["threads"]) or torch.get_num_threads()
        return max(1, min(n, tasks))

    # -- the interface ------------------------------------------------------------
    def estimate(
        self,
        frame: Frame,
        detections: Sequence[Detection] | None,
        models: Mapping[int, ObjectModel],
    ) -> list[PoseHypothesis]:
        """Vote and cluster per search (side by side), ICP of every search's best clusters in one batch,
        then each search's render-based scores."""
        p = self.params
        timings: Counter = Counter()
        clock = _Clock(timings, self.device)
        regions: dict[int, _Region] = {}  # this image's detection masks (and copies), each scanned once
        depth = torch.from_numpy(np.array(frame.depth)).to(self.device)
        if detections is None:
            cloud = organised_cloud(depth, frame.camera, clock=clock, kernels=str(p["kernels"]))
            pts, nrm = cloud.points[cloud.valid], cloud.normals[cloud.valid]
            targets = [self.model_for(models[o]) for o in sorted(models)]
            if targets:
                pts, nrm = self._prepare_full_scene(pts, nrm, targets, clock)
            scene = _Scene(frame, depth, cloud, pts, nrm)
            tasks = [(scene, m) for m in targets]
            search = self._search_full
        else:
            pick = dict(min_score=float(p["min_det_score"]), nms_iou=float(p["det_nms_iou"]),
                        max_count=int(p["max_detections"]),
                        per_object=search_caps(frame, int(p["searches_per_instance"])))
            chosen = select_detections([d for d in detections if d.obj_id in models and d.mask.any()], **pick,
                                       regions=regions)
            if p["expand_labels"]:  # the regions' other objects, through the same selection and rounds
                extra = label_alternatives(chosen, sorted(models), float(p["rival_iou"]), float(p["expand_score"]),
                                           search_caps(frame, 1), regions)
                chosen = select_detections(chosen + extra, **pick, regions=regions)
            tasks = [(frame, depth, det, self.model_for(models[det.obj_id])) for det in chosen]
            search = self._search_detection
        everything = list(range(len(tasks)))
        counts = search_caps(frame, 1) if detections is not None and p["score_bound"] else {}
        if counts:  # rounds, each raising the floor the next must reach (see _next_round)
            hyps, later = [], everything
            while later:
                now, later = self._next_round(later, tasks, hyps, counts)
                hyps += self._searches(search, tasks, now, clock)
        else:
            hyps = self._searches(search, tasks, everything, clock)
        if detections is not None:
            clock.t = CLOCK()  # the searches timed themselves
            hyps = penalise_rivals(hyps, float(p["rival_iou"]), float(p["rival_penalty"]), regions)
            clock("score")
        self.timings.update(timings)
        return hyps

    def _searches(self, search, tasks: list, batch: list[int], clock: _Clock) -> list[PoseHypothesis]:
        """The searches ``tasks[i]`` for i in ``batch`` (side by side), their ICP in one batch, their scores."""
        found = []
        for i, c in zip(batch, self._run(search, [tasks[i] for i in batch])):
            if c is not None:
                c.key = i
                found.append(c)
        if found and self.params["icp"]:
            clock.t = CLOCK()  # the searches timed themselves
            self._icp(found, clock)
        return [h for hyps in self._run(self._finish, [(c,) for c in found]) for h in hyps]

    @staticmethod
    def _next_round(todo: list[int], tasks: list, hyps: list[PoseHypothesis],
                    counts: Mapping[int, int]) -> tuple[list[int], list[int]]:
        """Which detections to search now, and which later; those that cannot matter are dropped.

        A hypothesis scores its render score (at most 1) times its detection's score, and BOP 19
        keeps only the best ``inst_count`` estimates of each object. Once an object has that many
        hypotheses, a detection scoring below the lowest of them can only add one that is never
        evaluated. Each round searches, per object, the next best ``inst_count`` detections that
        could still matter; the hypotheses it finds raise the floor for the next round, so a
        detection is searched only while it could still enter the object's best ``inst_count``
        (the same evaluated estimates as searching all, fewer searches). Objects without a count
        are all searched in round 0.
        """
        scores: dict[int, list[float]] = {}
        for h in hyps:
            scores.setdefault(h.obj_id, []).append(h.score)
        floor = {}
        for obj, k in counts.items():
            got = sorted(scores.get(obj, []), reverse=True)
            floor[obj] = got[k - 1] if len(got) >= k else -math.inf
        now, later, taken = [], [], Counter()
        for i in todo:  # in order of detection score, best first
            det = tasks[i][2]
            k = counts.get(det.obj_id)
            if k is None:
                now.append(i)
            elif det.score < floor[det.obj_id]:
                continue
            elif taken[det.obj_id] < k:
                now.append(i)
                taken[det.obj_id] += 1
            else:
                later.append(i)
        return now, later

    def _run(self, fn, tasks: list) -> list:
        """``fn(*task, clock)`` for every task, side by side when there are threads to spare."""
        threads = self._threads(len(tasks))
        if threads <= 1:
            return [self._call(fn, task) for task in tasks]
        previous = torch.get_num_threads()
        torch.set_num_threads(1)  # one core per search, not every search on every core
        try:
            with ThreadPoolExecutor(threads) as pool:
                return list(pool.map(lambda task: self._call(fn, task), tasks))
        finally:
            torch.set_num_threads(previous)

    def _call(self, fn, task):
        timings: Counter = Counter()
        try:
            return fn(*task, _Clock(timings, self.device))
        finally:
            with self._lock:
                self.timings.update(timings)

    # -- full scene ---------------------------------------------------------------
    def _prepare_full_scene(self, pts, nrm, targets: list[PPFModel], clock: _Clock):
        """Thin the cloud once for every object (half the finest step) and drop the supporting plane."""
        p = self.params
        finest = min(m.step for m in targets)
        keep = voxel_downsample_index(pts, nrm, 0.5 * finest, str(p["kernels"]))
        pts, nrm = pts[keep], nrm[keep]
        clock("sample")
        if p["remove_plane"]:
            plane = dominant_plane(pts, nrm, float(p["plane_tol"]) * finest, seed=int(p["seed"]))
            if plane is not None:
                pts, nrm = pts[~plane], nrm[~plane]
            clock("plane")
        return pts, nrm

    def _search_full(self, scene: _Scene, model: PPFModel, clock: _Clock) -> _Candidates | None:
        if len(scene.pts) < 10:
            return None
        keep = voxel_downsample_index(scene.pts, scene.nrm, model.step, str(self.params["kernels"]))
        s_pts, s_nrm = scene.pts[keep], scene.nrm[keep]
        clock("sample")
        refs = self._references(torch.arange(len(s_pts), device=s_pts.device))
        clusters = self._vote_and_cluster(model, s_pts, s_nrm, refs, clock)
        if clusters is None:
            return None
        return self._best_clusters(scene.frame, scene.depth, scene.cloud, None, clusters, model, None,
                                   (s_pts, s_nrm), (scene.pts, scene.nrm), clock)

    # -- masked -------------------------------------------------------------------
    def _search_detection(self, frame: Frame, depth: torch.Tensor, det: Detection, model: PPFModel,
                          clock: _Clock) -> _Candidates | None:
        import cv2

        p = self.params
        r = int(p["mask_dilation"])
        mask = np.asarray(det.mask)
        x, y, w, h = cv2.boundingRect(mask.view(np.uint8))  # the mask's own box, whatever bbox_xywh says
        margin = r + 4
        H, W = mask.shape
        x0, y0 = max(0, x - margin), max(0, y - margin)
        x1, y1 = min(W, x + w + margin), min(H, y + h + margin)
        core_np = np.array(mask[y0:y1, x0:x1], dtype=bool)  # its own (writable) copy
        if r > 0:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            region_np = cv2.dilate(core_np.astype(np.uint8), kernel).astype(bool)
        else:
            region_np = core_np
        cloud = organised_cloud(depth, frame.camera, (x0, y0, x1, y1), clock=clock, kernels=str(p["kernels"]))
        region = torch.from_numpy(region_np).to(self.device)
        if use_kernels(str(p["kernels"]), cloud.points.device) and cloud.points.dtype == torch.float32:
            from ._numba import region_points, voxel_pick  # the same points, samples and order in two passes

            got = region_points(cloud.points.numpy(), cloud.normals.numpy(), cloud.valid.numpy(), region_np, core_np)
            if len(got[0]) < 10:
                return None
            keep_np = voxel_pick(got[0], got[1], np.float32(model.step))
            pts, nrm = torch.from_numpy(got[0]), torch.from_numpy(got[1])
            s_pts, s_nrm = torch.from_numpy(got[0][keep_np]), torch.from_numpy(got[1][keep_np])
            candidates = torch.from_numpy(np.flatnonzero(got[2][keep_np]))
        else:
            core = torch.from_numpy(core_np).to(self.device)
            valid = cloud.valid & region
            pts, nrm = cloud.points[valid], cloud.normals[valid]
            if len(pts) < 10:
                return None
            keep = voxel_downsample_index(pts, nrm, model.step, str(p["kernels"]))
            s_pts, s_nrm = pts[keep], nrm[keep]
            candidates = torch.nonzero(core[valid][keep]).squeeze(1)
        clock("sample")
        if len(candidates) == 0 or len(s_pts) < 3:
            return None
        refs = self._references(candidates)
        clusters = self._vote_and_cluster(model, s_pts, s_nrm, refs, clock)
        if clusters is None:
            return None
        found = self._best_clusters(frame, depth, cloud, region, clusters, model, det, (s_pts, s_nrm), (pts, nrm),
                                    clock)
        found.mask_box = (x, y, x + w, y + h)
        return found

    # -- shared search ------------------------------------------------------------
    def _references(self, candidates: torch.Tensor) -> torch.Tensor:
        p = self.params
        gen = torch.Generator().manual_seed(int(p["seed"]))
        perm = torch.randperm(len(candidates), generator=gen).to(candidates.device)
        refs = candidates[perm[:: max(1, int(p["ref_stride"]))]]
        if int(p["max_refs"]) > 0:
            refs = refs[: int(p["max_refs"])]
        return refs

    def _vote_and_cluster(self, model: PPFModel, s_pts, s_nrm, refs, clock: _Clock):
        p = self.params
        stage_times: dict[str, float] = {}
        R, t, votes = vote(model, s_pts, s_nrm, refs, peaks_per_ref=int(p["peaks_per_ref"]),
                           max_bucket=int(p["max_bucket"]), max_partners=int(p["max_partners"]),
                           seed=int(p["seed"]), timings=stage_times, kernels=str(p["kernels"]))
        clock("vote")  # the remainder not attributed to peaks
        clock.timings["vote"] -= stage_times.get("peaks", 0.0)
        clock.timings["peaks"] += stage_times.get("peaks", 0.0)
        clusters = cluster_arrays(R, t, votes, model.symmetries.to(R.dtype),
                                  dist_thresh=p["cluster_dist"] * model.diameter,
                                  angle_thresh_deg=p["cluster_angle_deg"], max_clusters=int(p["max_clusters"]),
                                  kernel=use_kernels(str(p["kernels"]), R.device))
        clock("cluster")
        return clusters if len(clusters[2]) else None

    def _best_clusters(self, frame, depth, cloud: SceneCloud, region, clusters, model: PPFModel,
                       det, sparse, dense, clock: _Clock) -> _Candidates:
        """The clusters (R, t, votes: :func:`.clustering.cluster_arrays`) worth ICP, by a coarse point-based score;
        ``region`` is in the cloud's window."""
        p = self.params
        tol = p["support_tol"] * model.diameter
        Rs, ts, cluster_votes = clusters[0].double(), clusters[1].double(), clusters[2]
        # Inside a mask the voting samples rank the few clusters well enough (the same AR as the 4x denser
        # ICP samples, issue 16); in the whole scene, where 16 of 50 clusters go on, the denser ones rank
        # better (6 ycbv-like images: AR 0.294 vs 0.262).
        surf_p, surf_n = (model.points, model.normals) if det is not None else (model.dense_points, model.dense_normals)
        coarse = consistency_scores(Rs.float(), ts.float(), surf_p, surf_n, depth,
                                    cloud.normals, cloud.valid, frame.camera, tol, region=region,
                                    normals_origin=(cloud.x0, cloud.y0), kernels=str(p["kernels"]))
        top = torch.argsort(coarse, descending=True)[: int(p["refine_top"])]
        votes = cluster_votes.cpu()[top.cpu()]
        clock("score")
        return _Candidates(frame, model, det, Rs[top], ts[top], votes, sparse, dense)

    def _finish(self, c: _Candidates, clock: _Clock) -> list[PoseHypothesis]:
        """Final scores from renders (the model against the observed depth, and the mask), then NMS."""
        p = self.params
        model, det = c.model, c.det
        Rn, tn = c.R.cpu().numpy(), c.t.cpu().numpy()
        poses = [_Posed(R, t_) for R, t_ in zip(Rn, tn)]  # a Pose (validated, copied) only for those returned
        mask = None if det is None else np.asarray(det.mask)
        surface = None if mask is not None else (model.dense_points.cpu().numpy().astype(np.float64),
                                                 model.dense_normals.cpu().numpy().astype(np.float64))
        scores = torch.from_numpy(render_scores(
            self._raycaster, model.obj_id, poses, np.asarray(c.frame.depth), c.frame.camera,
            p["render_tol"] * model.diameter, mask, surface, int(p["render_step"]), int(p["render_rays"]),
            str(p["kernels"]), mask_box=c.mask_box,
        ))
        clock("render")
        if det is None:
            # Full scene: the geometric check alone cannot reject poses sunk into planes
            # that confirm one coplanar face; weigh in the cluster's share of the votes.
            scores = scores * (c.votes / c.votes.max().clamp_min(1e-9)).sqrt()
        order = torch.argsort(scores, descending=True)
        chosen: list[int] = []
        Rc, tc = c.R.cpu(), c.t.cpu()
        syms = model.symmetries.cpu().to(Rc.dtype)
        for i in order.tolist():  # non-maximum suppression over the few refined clusters
            if float(scores[i]) < p["min_score"]:
                break
            if chosen:
                ang, dist, _ = symmetric_distance(Rc[i], tc[i], Rc[chosen], tc[chosen], syms)
                if bool(((ang < math.radians(p["cluster_angle_deg"])) &
                         (dist < p["cluster_dist"] * model.diameter)).any()):
                    continue
            chosen.append(i)
            if len(chosen) >= int(p["max_hypotheses"]):
                break
        clock("score")
        det_score = 1.0 if det is None else det.score
        return [PoseHypothesis(model.obj_id, Pose(Rn[i], tn[i]), float(scores[i]) * det_score, det) for i in chosen]

    def _icp(self, found: list[_Candidates], clock: _Clock) -> None:
        """Point-to-plane ICP of every search's best clusters in one batch: coarse on the voting
        samples, then fine on denser ones (each pose on the points within 0.75 diameters of its model
        centre, at most ``icp_points`` of them). Updates the candidates' poses."""
        p = self.params
        iters, max_points = int(p["icp_iterations"]), int(p["icp_points"])
        gens = [torch.Generator().manual_seed(int(p["seed"]) * 1_000_003 + c.key) for c in found]
        models = self._models  # every search's model is one of them (model_for)
        order = sorted(models)  # every object's grid in one stack, built once per set of models
        index = {o: i for i, o in enumerate(order)}
        which = torch.cat([torch.full((len(c.R),), index[c.model.obj_id], dtype=torch.int64) for c in found])
        which = which.to(self.device)
        Rs = torch.cat([c.R for c in found])
        ts = torch.cat([c.t for c in found])
        fine_sets = [self._fine_points(c, str(p["kernels"])) for c in found]
        for stage, n_it in (("coarse", iters), ("fine", max(1, iters // 2))):
            sets = [c.sparse for c in found] if stage == "coarse" else fine_sets
            parts, at = [], 0
            for c, (sp, sn), gen in zip(found, sets, gens):
                k = len(c.R)
                parts.append(self._near_points(sp, sn, Rs[at:at + k], ts[at:at + k], c.model, gen, max_points,
                                               str(p["kernels"])))
                at += k
            q, qn, use = _pad_cat(parts)
            grids = self._grid_stack(stage, order, models)
            dist = grids.icp_distance[which]
            Rs, ts, _ = icp_batch(Rs, ts, q, qn, use, grids, which, dist, n_it, kernels=str(p["kernels"]))
        at = 0
        for c in found:
            k = len(c.R)
            c.R, c.t = Rs[at:at + k], ts[at:at + k]
            at += k
        clock("icp")

    def _grid_stack(self, stage: str, order: list[int], models: dict[int, PPFModel]) -> GridStack:
        key = (stage, tuple(order))
        with self._lock:
            stack = self._stacks.get(key)
            if stack is None:
                stack = GridStack([models[o].coarse_grid if stage == "coarse" else models[o].fine_grid for o in order])
                stack.icp_distance = torch.tensor([models[o].icp_distances[0 if stage == "coarse" else 1] for o in order],
                                                  dtype=torch.float64, device=self.device)
                if len(self._stacks) > 64:
                    self._stacks.clear()
                self._stacks[key] = stack
        return stack

    @staticmethod
    def _fine_points(c: _Candidates, kernels: str = "torch"):
        """The search's valid points near any of its poses, thinned to half the voting step."""
        model = c.model
        cen = ((c.R @ model.centre.to(c.R.dtype)[:, None])[..., 0] + c.t).to(c.dense[0].dtype)
        reach2 = (0.75 * model.diameter) ** 2
        pts = c.dense[0]
        if use_kernels(kernels, pts.device) and pts.dtype == torch.float32:
            from ._numba import near_pick  # the same points in one pass

            got = near_pick(pts.contiguous().numpy(), c.dense[1].contiguous().numpy(), cen.contiguous().numpy(),
                            np.float32(reach2), np.float32(0.5 * model.step))
            return torch.from_numpy(got[0]), torch.from_numpy(got[1])
        d = pts[:, None] - cen[None]
        near = (dot3(d, d) < reach2).any(1)
        d_pts, d_nrm = pts[near], c.dense[1][near]
        keep = voxel_downsample_index(d_pts, d_nrm, 0.5 * model.step, kernels)
        return d_pts[keep], d_nrm[keep]

    @staticmethod
    def _near_points(sp, sn, Rs, ts, model: PPFModel, gen, max_points: int, kernels: str = "torch"):
        """Each pose's scene points within 0.75 diameters of its model centre: (H, S, 3) points, normals, (H, S) use.

        A pose with more takes a seeded random sample of ``max_points`` (uniform priorities, a stable
        sort); ``kernels`` "auto" does it in one compiled CPU pass (the same points, the same order).
        """
        c = ((Rs @ model.centre.to(Rs.dtype)[:, None])[..., 0] + ts).to(sp.dtype)  # (H, 3)
        reach2 = (0.75 * model.diameter) ** 2
        prio = torch.rand((len(Rs), len(sp)), generator=gen).to(sp.device)
        if use_kernels(kernels, sp.device) and sp.dtype == torch.float32:
            from ._numba import near_sample

            q, qn, use = near_sample(sp.contiguous().numpy(), sn.contiguous().numpy(), c.contiguous().numpy(),
                                     np.float32(reach2), prio.contiguous().numpy(), int(max_points))
            return torch.from_numpy(q), torch.from_numpy(qn), torch.from_numpy(use)
        d = c[:, None] - sp[None]
        near = dot3(d, d) < reach2  # (H, S), term by term as the compiled pass
        counts = near.sum(1)
        S = min(int(counts.max()) if len(counts) else 0, max_points)
        H = len(Rs)
        if S == 0:
            return sp[:0][None].expand(H, 0, 3), sn[:0][None].expand(H, 0, 3), near[:, :0]
        # Near points first, each pose's in the order of its priorities: its first S columns are a sample of them.
        idx = torch.argsort(prio + (~near).to(sp.dtype) * 2.0, dim=1, stable=True)[:, :S]
        use = torch.gather(near, 1, idx)
        q, qn = sp[idx], sn[idx]
        return torch.where(use[..., None], q, 0.0), torch.where(use[..., None], qn, 0.0), use


def _pad_cat(parts):
    """Concatenate (H_i, S_i, 3) points, normals and (H_i, S_i) use masks along H, padding S with unused points
    (zeros), into arrays made once."""
    S = max(p[0].shape[1] for p in parts)
    H = sum(p[0].shape[0] for p in parts)
    q0, n0, u0 = parts[0]
    out_q, out_n, out_u = q0.new_zeros((H, S, 3)), n0.new_zeros((H, S, 3)), u0.new_zeros((H, S))
    at = 0
    for q, n, u in parts:
        h, s = q.shape[0], q.shape[1]
        out_q[at:at + h, :s] = q
        out_n[at:at + h, :s] = n
        out_u[at:at + h, :s] = u
        at += h
    return out_q, out_n, out_u


class PPFFull(PPFVoting):
    """The full-scene baseline: every target object searched in the whole scene."""

    name = "ppf-full"
    params_spec = PARAMS_FULL


class PPFMasked(PPFVoting):
    """The hybrid's pose stage: voting inside each detection's mask, for its object."""

    name = "ppf-masked"
    params_spec = PARAMS_MASKED
