"""Parameters of ``ppf-full`` and ``ppf-masked``: one typed declaration (no heavy imports: the registry reads it)."""
from __future__ import annotations

from posekit.params import Param, ParamSpec

__all__ = ["PARAMS", "PARAMS_FULL", "PARAMS_MASKED", "DEFAULTS_FULL", "DEFAULTS_MASKED"]

#: Every parameter of PPF voting; ``ppf-full`` and ``ppf-masked`` differ only in defaults.
PARAMS = ParamSpec(
    Param("sample_step", 0.05, "voxel size of model and scene sampling, times the model diameter", above=0, max=1),
    Param("dist_step", 0.05, "feature distance quantisation, times the model diameter", above=0, max=1),
    Param("angle_step_deg", 12.0, "feature angle quantisation, degrees", above=0, max=90),
    Param("alpha_bins", 30, "bins of the rotation angle about the reference normal", min=4, max=360),
    Param("spread", False, "also vote into the neighbouring feature bins"),
    Param("skip_planar_deg", 12.0, "drop near-coplanar pairs (model and scene), degrees; 0 keeps them", min=0, max=90),
    Param("max_model_points", 0, "cap on voting model points (a coarser step for big models); 0 = none", min=0),
    Param("peaks_per_ref", 3, "pose candidates taken per reference point", min=1, max=100),
    # 0 by measurement (issue 16). 1000 saves a third of the votes on big smooth models and keeps AR with the
    # true masks (four quick profiles, within 0.008), but not with a trained detector's masks (demo seed 0,
    # 10 test images: lmo-like 0.462 -> 0.420, tless-like 0.226 -> 0.217), nor for ppf-full (6 icbin-like
    # images: 0.346 -> 0.171): the common pairs carry the object where the region holds background.
    Param("max_bucket", 0, "scene pairs matching more model pairs than this do not vote; 0 = all vote", min=0),
    Param("cluster_dist", 0.1, "pose clustering distance, times the model diameter", above=0, max=2),
    Param("cluster_angle_deg", 18.0, "pose clustering angle, degrees", above=0, max=180),
    Param("max_clusters", 12, "clusters formed and coarsely scored", min=1),
    Param("icp", True, "refine the best clusters by point-to-plane ICP"),
    Param("icp_points", 1500, "scene points each pose's ICP uses at most (a seeded random sample beyond)", min=6),
    Param("icp_iterations", 15, "ICP iterations (coarse; the fine pass runs half as many)", min=1, max=1000),
    Param("support_tol", 0.03, "coarse point-based scoring tolerance, times the model diameter", above=0, max=1),
    Param("render_tol", 0.02, "final render-based scoring tolerance, times the model diameter", above=0, max=1),
    Param("render_step", 1, "final scoring renders every N-th pixel of the pose's window in each direction",
          min=1, max=8),
    # 16384 (a 128 x 128 window) by measurement (issue 16: demo seeds 0/1/2, trained detectors, 20 test images per
    # profile, 2 workers): AR unchanged on all 12 profile runs; only big ycbv-like windows are thinned (ycbv-like
    # seed 0: pose 0.50 -> 0.44 s per image, the rest within noise). 8192 also thins lmo-like's and cost AR (lmo-like
    # seed 0 0.617 -> 0.606, ycbv-like seed 2 0.736 -> 0.722); render_step 2 everywhere cost more (lmo-like seed 0
    # 0.617 -> 0.585).
    Param("render_rays", 16384, "final scoring renders a window of more pixels than this every N-th pixel, N the "
          "smallest that fits (big objects near the camera); 0 = no cap", min=0),
    Param("min_score", 0.1, "hypotheses scoring lower are dropped", min=0, max=1),
    Param("device", "cpu", "torch device of the voting", type="device"),
    Param("kernels", "auto", "auto: on the CPU, compiled kernels (numba) run every per-search step (cloud, sampling, "
          "pairs, votes and peaks, clustering, scores, ICP); torch: torch code only (what CUDA runs)",
          choices=("auto", "torch")),
    Param("seed", 0, "seeds the choice of reference points and partners", min=0),
    Param("use_detections", True, "vote inside each detection's mask (ppf-masked) or over the whole scene"),
    Param("ref_stride", 5, "every N-th scene point (in random order) is a reference point", min=1),
    Param("max_refs", 20, "most reference points per search; 0 = all", min=0),
    Param("max_partners", 60, "partner points sampled per reference; 0 = every scene point", min=0),
    Param("refine_top", 3, "clusters refined by ICP and scored by rendering", min=1),
    Param("max_hypotheses", 1, "poses returned per detection (ppf-masked) or object (ppf-full)", min=1),
    Param("mask_dilation", 3, "pixels the detection mask is dilated by before voting", min=0, max=50),
    Param("min_det_score", 0.05, "detections scoring lower get no pose search (ppf-masked)", min=0, max=1),
    Param("det_nms_iou", 0.5, "a detection whose mask overlaps a better one of its object by more than this IoU "
          "gets no pose search (ppf-masked); 1 = search every one", min=0, max=1),
    # 0 by measurement (issue 16, trained detectors, first 5 test images): capping at N x inst_count by
    # detection score drops the right detection too often, since the pose stage re-scores them
    # (AR lmo-like 0.467 -> 0.437 at N=3, ycbv-like 0.454 -> 0.367 at N=3; N=5 on lmo-like: same AR, 2 % faster).
    Param("searches_per_instance", 0, "pose searches per object at most N x the image's instance count of it "
          "(BOP 19 counts only the best inst_count estimates), best detections first (ppf-masked); 0 = no cap",
          min=0),
    Param("score_bound", True, "skip a detection once its object has inst_count hypotheses scoring above the "
          "detection's score (a hypothesis scores at most its detection's score; BOP 19 evaluates only the best "
          "inst_count): the same evaluated estimates, fewer searches (ppf-masked; needs the image's instance counts)"),
    Param("max_detections", 0, "pose searches per image at most, best detections first (ppf-masked); 0 = all",
          min=0),
    # 0.8 and 0.2 by measurement (demo seeds 0/1/2, trained detectors, first 20 test images): tless-like AR
    # 0.408/0.423/0.652 -> 0.465/0.478/0.710, the other profiles the same. At IoU 0.5 tless-like gained as much, but
    # a detection of an occluding object (IoU 0.56 with the one behind) demoted a right one: ycbv-like seed 1, first
    # 4 images, 0.744 -> 0.694 (0.744 at 0.8). A penalty of 0.5, or comparing the scores instead of the fits, gained less.
    Param("rival_iou", 0.8, "a hypothesis whose detection mask overlaps a better-fitting hypothesis of another "
          "object by more than this mask IoU is penalised (ppf-masked: one surface is one object)", min=0, max=1),
    Param("rival_penalty", 0.2, "... its score is multiplied by this (the render fit decides between look-alike "
          "labels of one region); 1 = off", min=0, max=1),
    # off by measurement (demo seeds 0/1/2, trained detectors, first 20 test images): tless-like AR 0.465/0.478/0.710
    # -> 0.541/0.523/0.725, the other profiles the same to 0.001, at 9-20 % more time per image on average (lmo-like
    # 0.18-0.20 -> 0.25-0.27 s for nothing). Without the instance counts' limit lmo-like and ycbv-like lost up to 0.09.
    Param("expand_labels", False, "also search each detection's region as every other object of the image that no "
          "detection overlapping it by more than rival_iou names, if fewer detections name that object than the "
          "image holds (ppf-masked: look-alike objects a detector mislabels; the rival penalty then ranks the labels "
          "by fit). More AR on look-alike parts, more searches"),
    Param("expand_score", 0.5, "... such a search's detection score, times the detection's it copies", above=0, max=1),
    Param("remove_plane", False, "drop the scene's dominant plane (a supporting table) before voting (ppf-full)"),
    Param("plane_tol", 0.5, "distance to the dominant plane that counts as on it, times the finest sampling step",
          above=0, max=10),
    Param("threads", 0, "searches of one image run side by side on this many threads; 0 = torch's thread count "
          "(1 in a one-thread worker)", min=0, max=256),
)
# The baseline votes with every scene point as a partner: sampling partners in a
# cluttered scene leaves too few on the object. Inside a mask every partner is on
# the object, so a sample suffices.
# ref_stride 40: the fastest setting whose AR on lmo-like is no lower than the old default's
# (issue 16's knob table: stride 5 -> 40 costs little AR once voting is exact per pair;
# coarser sampling_step or sampled partners cost much more).
PARAMS_FULL = PARAMS.with_defaults(use_detections=False, ref_stride=40, max_refs=0, max_partners=0, max_clusters=50,
                                   refine_top=16, max_hypotheses=5)
PARAMS_MASKED = PARAMS
DEFAULTS_FULL = PARAMS_FULL.defaults
DEFAULTS_MASKED = PARAMS_MASKED.defaults
