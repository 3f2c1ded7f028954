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

from .clustering import Cluster, cluster_poses, symmetric_distance
from .defaults import DEFAULTS_FULL, DEFAULTS_MASKED, PARAMS_FULL, PARAMS_MASKED
from .model import PPFModel, PPFParams, voxel_downsample_index
from .refine import consistency_scores, icp_batch, render_scores
from .scene import SceneCloud, dominant_plane, organised_cloud
from .voting import vote

__all__ = ["PPFVoting", "PPFFull", "PPFMasked", "DEFAULTS_FULL", "DEFAULTS_MASKED", "select_detections"]

#: Scene points ICP uses per pose at most (a seeded random subset beyond): plenty for 6 unknowns.
_ICP_POINTS = 1500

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


def select_detections(detections: Sequence[Detection], min_score: float, nms_iou: float,
                      max_count: int = 0) -> list[Detection]:
    """The detections worth a pose search: above ``min_score``, one per overlapping group of one object.

    Greedy non-maximum suppression by mask IoU among detections of the same
    object: a detection whose mask overlaps a better-scored one of its object by
    more than ``nms_iou`` would only repeat that search. ``max_count`` > 0 keeps
    the best that many. Order: by score, best first.
    """
    kept: list[Detection] = []
    for det in sorted(detections, key=lambda d: -d.score):
        if det.score < min_score:
            break
        if nms_iou < 1.0:
            mask = np.asarray(det.mask)
            area = int(mask.sum())
            dup = False
            for k in kept:
                if k.obj_id != det.obj_id or not _boxes_overlap(k.bbox_xywh, det.bbox_xywh):
                    continue
                km = np.asarray(k.mask)
                inter = int(np.logical_and(km, mask).sum())
                union = area + int(km.sum()) - inter
                if union > 0 and inter / union > nms_iou:
                    dup = True
                    break
            if dup:
                continue
        kept.append(det)
        if 0 < max_count <= len(kept):
            break
    return kept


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
        p = self.params
        timings: Counter = Counter()
        clock = _Clock(timings, self.device)
        depth = torch.from_numpy(np.array(frame.depth)).to(self.device)
        if detections is None:
            cloud = organised_cloud(depth, frame.camera, clock=clock)
            pts, nrm = cloud.points[cloud.valid], cloud.normals[cloud.valid]
            targets = [self.model_for(models[o]) for o in sorted(models)]
            if targets:
                pts, nrm = self._prepare_full_scene(pts, nrm, targets, clock)
            scene = _Scene(frame, depth, cloud, pts, nrm)
            tasks = [(scene, m, None) for m in targets]
        else:
            chosen = select_detections([d for d in detections if d.obj_id in models and d.mask.any()],
                                       float(p["min_det_score"]), float(p["det_nms_iou"]), int(p["max_detections"]))
            tasks = [(frame, depth, det, self.model_for(models[det.obj_id])) for det in chosen]
        out = self._run(tasks, detections is None)
        self.timings.update(timings)
        return [h for hyps in out for h in hyps]

    def _run(self, tasks: list, full: bool) -> list[list[PoseHypothesis]]:
        """Every search of the image, side by side when there are threads to spare."""
        fn = self._search_full if full else self._search_detection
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

    def _call(self, fn, task) -> list[PoseHypothesis]:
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
        keep = voxel_downsample_index(pts, nrm, 0.5 * finest)
        pts, nrm = pts[keep], nrm[keep]
        clock("sample")
        if p["remove_plane"]:
            plane = dominant_plane(pts, nrm, float(p["plane_tol"]) * finest, seed=int(p["seed"]))
            if plane is not None:
                pts, nrm = pts[~plane], nrm[~plane]
            clock("plane")
        return pts, nrm

    def _search_full(self, scene: _Scene, model: PPFModel, _none, clock: _Clock) -> list[PoseHypothesis]:
        p = self.params
        if len(scene.pts) < 10:
            return []
        keep = voxel_downsample_index(scene.pts, scene.nrm, model.step)
        s_pts, s_nrm = scene.pts[keep], scene.nrm[keep]
        clock("sample")
        refs = self._references(torch.arange(len(s_pts), device=s_pts.device))
        clusters = self._vote_and_cluster(model, s_pts, s_nrm, refs, clock)
        if not clusters:
            return []
        return self._refine_and_score(scene.frame, scene.depth, scene.cloud, None, clusters, model, None,
                                      (s_pts, s_nrm), (scene.pts, scene.nrm), clock)

    # -- masked -------------------------------------------------------------------
    def _search_detection(self, frame: Frame, depth: torch.Tensor, det: Detection, model: PPFModel,
                          clock: _Clock) -> list[PoseHypothesis]:
        import cv2

        p = self.params
        r = int(p["mask_dilation"])
        mask = np.asarray(det.mask)
        x, y, w, h = cv2.boundingRect(mask.view(np.uint8))  # the mask's own box, whatever bbox_xywh says
        margin = r + 4
        H, W = mask.shape
        x0, y0 = max(0, x - margin), max(0, y - margin)
        x1, y1 = min(W, x + w + margin), min(H, y + h + margin)
        core_np = np.ascontiguousarray(mask[y0:y1, x0:x1])
        if r > 0:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            region_np = cv2.dilate(core_np.astype(np.uint8), kernel).astype(bool)
        else:
            region_np = core_np
        cloud = organised_cloud(depth, frame.camera, (x0, y0, x1, y1), clock=clock)
        region = torch.from_numpy(region_np).to(self.device)
        core = torch.from_numpy(core_np).to(self.device)
        valid = cloud.valid & region
        pts, nrm = cloud.points[valid], cloud.normals[valid]
        if len(pts) < 10:
            return []
        keep = voxel_downsample_index(pts, nrm, model.step)
        s_pts, s_nrm = pts[keep], nrm[keep]
        candidates = torch.nonzero(core[valid][keep]).squeeze(1)
        clock("sample")
        if len(candidates) == 0 or len(s_pts) < 3:
            return []
        refs = self._references(candidates)
        clusters = self._vote_and_cluster(model, s_pts, s_nrm, refs, clock)
        if not clusters:
            return []
        hyps = self._refine_and_score(frame, depth, cloud, region, clusters, model, det, (s_pts, s_nrm),
                                      (pts, nrm), clock)
        return [PoseHypothesis(h.obj_id, h.pose, h.score * det.score, det) for h in hyps]

    # -- shared search ------------------------------------------------------------
    def _references(self, candidates: torch.Tensor) -> torch.Tensor:
        p = self.params
        gen = torch.Generator().manual_seed(int(p["seed"]))
        perm = torch.randperm(len(candidates), generator=gen).to(candidates.device)
        refs = candidates[perm[:: max(1, int(p["ref_stride"]))]]
        if int(p["max_refs"]) > 0:
            refs = refs[: int(p["max_refs"])]
        return refs

    def _vote_and_cluster(self, model: PPFModel, s_pts, s_nrm, refs, clock: _Clock) -> list[Cluster]:
        p = self.params
        stage_times: dict[str, float] = {}
        R, t, votes = vote(model, s_pts, s_nrm, refs, peaks_per_ref=int(p["peaks_per_ref"]),
                           max_bucket=int(p["max_bucket"]), max_partners=int(p["max_partners"]),
                           seed=int(p["seed"]), timings=stage_times)
        clock("vote")  # the remainder not attributed to peaks
        clock.timings["vote"] -= stage_times.get("peaks", 0.0)
        clock.timings["peaks"] += stage_times.get("peaks", 0.0)
        clusters = cluster_poses(R, t, votes, model.symmetries.to(R.dtype),
                                 dist_thresh=p["cluster_dist"] * model.diameter,
                                 angle_thresh_deg=p["cluster_angle_deg"], max_clusters=int(p["max_clusters"]))
        clock("cluster")
        return clusters

    def _refine_and_score(self, frame, depth, cloud: SceneCloud, region, clusters: list[Cluster], model: PPFModel,
                          det, sparse, dense, clock: _Clock) -> list[PoseHypothesis]:
        """ICP on the best clusters, then the final scores from renders; ``region`` is in the cloud's window."""
        p = self.params
        tol = p["support_tol"] * model.diameter
        Rs = torch.stack([c.R for c in clusters]).double()
        ts = torch.stack([c.t for c in clusters]).double()
        # Coarse scores of the cluster centres pick which ones get ICP.
        coarse = consistency_scores(Rs.float(), ts.float(), model.dense_points, model.dense_normals, depth,
                                    cloud.normals, cloud.valid, frame.camera, tol, region=region,
                                    normals_origin=(cloud.x0, cloud.y0))
        top = torch.argsort(coarse, descending=True)[: int(p["refine_top"])]
        Rs, ts = Rs[top], ts[top]
        votes = torch.tensor([clusters[i].votes for i in top.tolist()], dtype=torch.float64)
        vote_share = (votes / votes.max().clamp_min(1e-9)).sqrt()
        clock("score")
        if p["icp"]:
            Rs, ts = self._icp(Rs, ts, model, sparse, dense)
            clock("icp")
        # Final scores: the rendered model against the observed depth (and the mask).
        poses = [Pose(R, t_) for R, t_ in zip(Rs.cpu().numpy(), ts.cpu().numpy())]
        mask = None if det is None else np.asarray(det.mask)
        surface = None if mask is not None else (model.dense_points.cpu().numpy().astype(np.float64),
                                                 model.dense_normals.cpu().numpy().astype(np.float64))
        scores = torch.from_numpy(render_scores(
            self._raycaster, model.obj_id, poses, np.asarray(frame.depth), frame.camera,
            p["render_tol"] * model.diameter, mask, surface, int(p["render_step"]),
        ))
        clock("render")
        if det is None:
            # Full scene: the geometric check alone cannot reject poses sunk into planes
            # that confirm one coplanar face; weigh in the cluster's share of the votes.
            scores = scores * vote_share
        order = torch.argsort(scores, descending=True)
        chosen: list[int] = []
        Rc, tc = Rs.cpu(), ts.cpu()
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
        return [PoseHypothesis(model.obj_id, poses[i], float(scores[i]), det) for i in chosen]

    def _icp(self, Rs, ts, model: PPFModel, sparse, dense):
        """Point-to-plane ICP of every pose at once: coarse on the voting samples, then fine on denser ones.

        ``sparse`` = (points, normals) of the scene sampled at the voting step, ``dense``
        the search's valid points (mask or scene); each pose uses the points within
        0.75 diameters of its model centre, at most :data:`_ICP_POINTS` of them.
        """
        p = self.params
        iters = int(p["icp_iterations"])
        d_coarse, d_fine = model.icp_distances
        centre = model.dense_points.double().mean(0)
        radius = 0.75 * model.diameter
        # The dense points near any pose, thinned to half the voting step.
        c = ((Rs @ centre[:, None])[..., 0] + ts).to(dense[0].dtype)
        near_any = (torch.cdist(dense[0], c) < radius).any(1)
        d_pts, d_nrm = dense[0][near_any], dense[1][near_any]
        keep = voxel_downsample_index(d_pts, d_nrm, 0.5 * model.step)
        fine_s = (d_pts[keep], d_nrm[keep])
        gen = torch.Generator().manual_seed(int(p["seed"]))
        for (sp, sn), grid, mp, mn, dist, n_it in (
                (sparse, model.coarse_grid, model.points, model.normals, d_coarse, iters),
                (fine_s, model.fine_grid, model.dense_points, model.dense_normals, d_fine, max(1, iters // 2))):
            q, qn, use = self._near_points(sp, sn, Rs, ts, centre, radius, gen)
            Rs, ts, _ = icp_batch(Rs, ts, q, qn, use, grid, mp, mn, dist, n_it)
        return Rs, ts

    @staticmethod
    def _near_points(sp, sn, Rs, ts, centre, radius: float, gen):
        """Each pose's scene points within ``radius`` of its model centre: (H, S, 3) points, normals, (H, S) use."""
        c = (Rs @ centre.to(Rs.dtype)[:, None])[..., 0] + ts  # (H, 3)
        near = torch.cdist(c.to(sp.dtype), sp) < radius  # (H, S)
        counts = near.sum(1)
        S = int(counts.max()) if len(counts) else 0
        S = min(S, _ICP_POINTS)
        H = len(Rs)
        if S == 0:
            return sp[:0][None].expand(H, 0, 3), sn[:0][None].expand(H, 0, 3), near[:, :0]
        # Random priorities, near points first: each pose's first S columns are a sample of its near points.
        prio = torch.rand(near.shape, generator=gen).to(sp.device) + (~near).to(sp.dtype) * 2.0
        idx = torch.argsort(prio, dim=1)[:, :S]
        use = torch.gather(near, 1, idx)
        return sp[idx], sn[idx], use


class PPFFull(PPFVoting):
    """The full-scene baseline: every target object searched in the whole scene."""

    name = "ppf-full"
    params_spec = PARAMS_FULL


class PPFMasked(PPFVoting):
    """The hybrid's pose stage: voting inside each detection's mask, for its object."""

    name = "ppf-masked"
    params_spec = PARAMS_MASKED
