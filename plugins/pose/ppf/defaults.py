"""Default parameters of ``ppf-full`` and ``ppf-masked`` (no heavy imports: the registry reads them)."""
from __future__ import annotations

from typing import Any

_COMMON = {
    "sample_step": 0.05,  # voxel size, times the diameter (model and scene)
    "dist_step": 0.05,  # feature distance quantisation, times the diameter
    "angle_step_deg": 12.0,
    "alpha_bins": 30,
    "spread": False,
    "skip_planar_deg": 12.0,  # drop near-coplanar pairs (model and scene); 0 = keep
    "max_model_points": 0,  # cap on voting model points (coarser step for big models); 0 = none
    "peaks_per_ref": 3,
    "max_bucket": 0,  # scene pairs matching more model pairs than this do not vote; 0 = all vote
    "cluster_dist": 0.1,  # times the diameter
    "cluster_angle_deg": 18.0,
    "max_clusters": 12,  # clusters formed and coarsely scored
    "icp": True,
    "icp_iterations": 15,
    "support_tol": 0.03,  # times the diameter: coarse point-based scoring of clusters
    "render_tol": 0.02,  # times the diameter: final render-based scoring
    "min_score": 0.1,
    "device": "cpu",
    "seed": 0,
}
# The baseline votes with every scene point as a partner: sampling partners in a
# cluttered scene leaves too few on the object. Inside a mask every partner is on
# the object, so a sample suffices.
DEFAULTS_FULL: dict[str, Any] = {
    **_COMMON, "use_detections": False, "ref_stride": 5, "max_refs": 0, "max_partners": 0,
    "max_clusters": 50, "refine_top": 16, "max_hypotheses": 5, "mask_dilation": 3,
}
DEFAULTS_MASKED: dict[str, Any] = {
    **_COMMON, "use_detections": True, "ref_stride": 5, "max_refs": 20, "max_partners": 60,
    "refine_top": 3, "max_hypotheses": 1, "mask_dilation": 3,
}
