"""The ``ppf-full`` and ``ppf-masked`` pose estimators: one implementation.

``ppf-full`` is the baseline: for every target object it votes with reference
points spread over the whole scene. ``ppf-masked`` (the hybrid's second stage)
votes only with points inside each detection's (slightly dilated) mask, for
that detection's object. Both refine the best clusters with point-to-plane
ICP and score them against the depth image; the same code with different
defaults (see plugins/builtin.py).
"""
from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from posekit.interfaces import PoseEstimator
from posekit.render import ModelRaycaster
from posekit.types import Detection, Frame, ObjectModel, Pose, PoseHypothesis

from .defaults import DEFAULTS_FULL, DEFAULTS_MASKED, PARAMS_FULL, PARAMS_MASKED
from .clustering import Cluster, cluster_poses, symmetric_distance
from .model import PPFModel, PPFParams, voxel_downsample_index
from .refine import consistency_scores, icp_refine, render_scores
from .scene import SceneCloud, organised_cloud
from .voting import vote

__all__ = ["PPFVoting", "PPFFull", "PPFMasked", "DEFAULTS_FULL", "DEFAULTS_MASKED"]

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
        #: Seconds spent per stage (cloud, sample, vote, cluster, icp, score), summed over calls.
        self.timings: Counter = Counter()

    @contextmanager
    def _timed(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[stage] += time.perf_counter() - t0

    @property
    def wants_detections(self) -> bool:
        """Whether the pipeline should run a detector before this estimator."""
        return bool(self.params["use_detections"])

    def setup(self, split) -> None:
        """Build (or load from cache) the model description of every object of the split."""
        from tqdm import tqdm

        models = split.models
        for obj_id in tqdm(sorted(models), desc="PPF models", unit="obj", leave=False):
            self.model_for(models[obj_id])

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
        self._meshes[model.obj_id] = model.mesh
        if model.obj_id not in self._models:
            self._models[model.obj_id] = PPFModel.build(model, self.ppf_params, device=str(self.device))
        return self._models[model.obj_id]

    # -- the interface ------------------------------------------------------------
    def estimate(
        self,
        frame: Frame,
        detections: Sequence[Detection] | None,
        models: Mapping[int, ObjectModel],
    ) -> list[PoseHypothesis]:
        depth = torch.from_numpy(np.array(frame.depth)).to(self.device)
        if detections is None:
            with self._timed("cloud"):
                cloud = organised_cloud(depth, frame.camera)
            out = []
            for obj_id in sorted(models):
                out += self._search(frame, depth, cloud, None, self.model_for(models[obj_id]), None)
            return out
        out = []
        for det in detections:
            if det.obj_id not in models or not det.mask.any():
                continue
            out += self._estimate_detection(frame, depth, det, self.model_for(models[det.obj_id]))
        return out

    # -- masked -------------------------------------------------------------------
    def _estimate_detection(self, frame: Frame, depth: torch.Tensor, det: Detection, model: PPFModel):
        import cv2

        r = int(self.params["mask_dilation"])
        mask = np.asarray(det.mask)
        if r > 0:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            dilated = cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
        else:
            dilated = mask
        ys, xs = np.nonzero(dilated)
        margin = 4
        roi = (int(xs.min()) - margin, int(ys.min()) - margin, int(xs.max()) + margin + 1, int(ys.max()) + margin + 1)
        with self._timed("cloud"):
            cloud = organised_cloud(depth, frame.camera, roi)
        region = torch.from_numpy(dilated).to(self.device)
        core = torch.from_numpy(mask.copy()).to(self.device)
        hyps = self._search(frame, depth, cloud, (region, core), model, det)
        if det is not None:
            hyps = [PoseHypothesis(h.obj_id, h.pose, h.score * det.score, det) for h in hyps]
        return hyps

    # -- shared search ------------------------------------------------------------
    def _search(self, frame, depth, cloud: SceneCloud, masks, model: PPFModel, det: Detection | None):
        p = self.params
        h, w = cloud.shape
        valid = cloud.valid
        full_region = None
        if masks is not None:
            region, core = masks
            full_region = region
            sub = (slice(cloud.y0, cloud.y0 + h), slice(cloud.x0, cloud.x0 + w))
            valid = valid & region[sub]
            core_sub = core[sub]
        pts = cloud.points[valid]
        nrm = cloud.normals[valid]
        if len(pts) < 10:
            return []
        with self._timed("sample"):
            keep = voxel_downsample_index(pts, nrm, model.step)
            s_pts, s_nrm = pts[keep], nrm[keep]
        if masks is not None:
            is_core = core_sub[valid][keep]
            candidates = torch.nonzero(is_core).squeeze(1)
        else:
            candidates = torch.arange(len(s_pts), device=s_pts.device)
        if len(candidates) == 0 or len(s_pts) < 3:
            return []
        gen = torch.Generator().manual_seed(int(p["seed"]))
        perm = torch.randperm(len(candidates), generator=gen).to(candidates.device)
        refs = candidates[perm[:: max(1, int(p["ref_stride"]))]]
        if int(p["max_refs"]) > 0:
            refs = refs[: int(p["max_refs"])]
        with self._timed("vote"):
            R, t, votes = vote(model, s_pts, s_nrm, refs, peaks_per_ref=int(p["peaks_per_ref"]),
                               max_bucket=int(p["max_bucket"]), max_partners=int(p["max_partners"]),
                               seed=int(p["seed"]))
        with self._timed("cluster"):
            clusters = cluster_poses(R, t, votes, model.symmetries.to(R.dtype),
                                     dist_thresh=p["cluster_dist"] * model.diameter,
                                     angle_thresh_deg=p["cluster_angle_deg"], max_clusters=int(p["max_clusters"]))
        if not clusters:
            return []
        return self._refine_and_score(frame, depth, cloud, pts, nrm, clusters, model, det, full_region,
                                      (s_pts, s_nrm))

    def _refine_and_score(self, frame, depth, cloud, pts, nrm, clusters: list[Cluster], model: PPFModel,
                          det, region, sparse=None) -> list[PoseHypothesis]:
        p = self.params
        full_normals, full_valid = self._frame_normals(frame, depth, cloud)
        tol = p["support_tol"] * model.diameter

        def score(R, t):
            return consistency_scores(R.float(), t.float(), model.dense_points, model.dense_normals, depth,
                                      full_normals, full_valid, frame.camera, tol, region=region)

        Rs = torch.stack([c.R for c in clusters]).double()
        ts = torch.stack([c.t for c in clusters]).double()
        # Coarse scores of the cluster centres pick which ones get ICP.
        with self._timed("score"):
            coarse = score(Rs, ts)
        top = torch.argsort(coarse, descending=True)[: int(p["refine_top"])]
        Rs, ts = Rs[top], ts[top]
        votes = torch.tensor([clusters[i].votes for i in top.tolist()], dtype=torch.float64)
        vote_share = (votes / votes.max().clamp_min(1e-9)).sqrt()
        if p["icp"]:
            with self._timed("icp"):
                Rs, ts = self._icp(Rs, ts, pts, nrm, model, sparse)
        # Final scores: the rendered model against the observed depth (and the mask).
        poses = [Pose(R.cpu().numpy(), t_.cpu().numpy()) for R, t_ in zip(Rs, ts)]
        if model.obj_id not in self._raycaster:
            self._raycaster.add_mesh(model.obj_id, self._meshes[model.obj_id])
        mask = None if det is None else np.asarray(det.mask)
        with self._timed("render"):
            surface = None if mask is not None else (model.dense_points.cpu().numpy().astype(np.float64),
                                                     model.dense_normals.cpu().numpy().astype(np.float64))
            scores = torch.from_numpy(render_scores(
                self._raycaster, model.obj_id, poses, np.asarray(frame.depth), frame.camera,
                p["render_tol"] * model.diameter, mask, surface,
            ))
        if det is None:
            # Full scene: the geometric check alone cannot reject poses sunk into planes
            # that confirm one coplanar face; weigh in the cluster's share of the votes.
            scores = scores * vote_share
        order = torch.argsort(scores, descending=True)
        chosen: list[int] = []
        syms = model.symmetries.to(Rs.dtype)
        for i in order.tolist():  # non-maximum suppression over the few refined clusters
            if float(scores[i]) < p["min_score"]:
                break
            if chosen:
                ang, dist, _ = symmetric_distance(Rs[i], ts[i], Rs[chosen], ts[chosen], syms)
                if bool(((ang < math.radians(p["cluster_angle_deg"])) &
                         (dist < p["cluster_dist"] * model.diameter)).any()):
                    continue
            chosen.append(i)
            if len(chosen) >= int(p["max_hypotheses"]):
                break
        out = []
        for i in chosen:
            out.append(PoseHypothesis(model.obj_id, poses[i], float(scores[i]), det))
        return out

    def _icp(self, Rs, ts, pts, nrm, model: PPFModel, sparse=None):
        """Point-to-plane ICP of each pose: coarse on the voting samples, then fine on dense ones.

        ``sparse`` = (points, normals) of the scene sampled at the voting step.
        """
        p = self.params
        iters = int(p["icp_iterations"])
        coarse_m = (model.points.cpu().numpy().astype(np.float64), model.normals.cpu().numpy().astype(np.float64))
        fine_m = (model.dense_points.cpu().numpy().astype(np.float64),
                  model.dense_normals.cpu().numpy().astype(np.float64))
        dense = voxel_downsample_index(pts, nrm, 0.5 * model.step)
        fine_s = (pts[dense].cpu().numpy(), nrm[dense].cpu().numpy())
        coarse_s = fine_s if sparse is None else (sparse[0].cpu().numpy(), sparse[1].cpu().numpy())
        centre = fine_m[0].mean(0)
        out_R, out_t = [], []
        for R1, t1 in zip(Rs.cpu().numpy(), ts.cpu().numpy()):
            for (mp, mn), (sp, sn), dist, n_it in ((coarse_m, coarse_s, 1.5 * model.step, iters),
                                                   (fine_m, fine_s, 0.5 * model.step, max(1, iters // 2))):
                near = np.linalg.norm(sp - (R1 @ centre + t1), axis=1) < 0.75 * model.diameter
                R1, t1, _ = icp_refine(R1, t1, mp, mn, sp[near], sn[near], dist, n_it)
            out_R.append(R1)
            out_t.append(t1)
        return (torch.from_numpy(np.stack(out_R)).to(self.device), torch.from_numpy(np.stack(out_t)).to(self.device))

    def _frame_normals(self, frame, depth, cloud: SceneCloud):
        """Full-image normals for scoring: the cloud's, pasted into an image-sized array."""
        H, W = depth.shape
        if cloud.shape == (H, W):
            return cloud.normals, cloud.valid
        normals = torch.zeros(H, W, 3, device=depth.device)
        valid = torch.zeros(H, W, dtype=torch.bool, device=depth.device)
        h, w = cloud.shape
        normals[cloud.y0:cloud.y0 + h, cloud.x0:cloud.x0 + w] = cloud.normals
        valid[cloud.y0:cloud.y0 + h, cloud.x0:cloud.x0 + w] = cloud.valid
        return normals, valid


class PPFFull(PPFVoting):
    """The full-scene baseline: every target object searched in the whole scene."""

    name = "ppf-full"
    params_spec = PARAMS_FULL


class PPFMasked(PPFVoting):
    """The hybrid's pose stage: voting inside each detection's mask, for its object."""

    name = "ppf-masked"
    params_spec = PARAMS_MASKED
