"""Parameters of the ``featurepoint`` verifier: one typed declaration (no heavy imports: the registry reads it)."""
from __future__ import annotations

from posekit.params import Param, ParamSpec

__all__ = ["FEATUREPOINT_PARAMS", "FEATUREPOINT_DEFAULTS"]

FEATUREPOINT_PARAMS = ParamSpec(
    Param("detector", "auto", "feature points: auto = SIFT when OpenCV has it, else ORB",
          choices=("auto", "sift", "orb", "akaze")),
    Param("matching", "both", "ratio-test matches, descriptors compared at the predicted positions, or both",
          choices=("ratio", "guided", "both")),
    Param("ratio", 0.9, "Lowe's ratio test", above=0, max=1),
    Param("guided_ratio", 0.7, "a guided match: descriptor distance under this times its median to unrelated ones",
          above=0, max=1),
    Param("min_matches", 4, "consistent matches the chosen symmetric pose needs", min=1),
    Param("min_margin", 2.0, "... and how much more soft-count than the input pose it has", min=0),
    Param("max_symmetries", 24, "symmetric poses rendered per hypothesis (the rest are scored from their cells)",
          min=1),
    Param("max_per_object", 3, "resolve only the best N hypotheses of each object per image; 0 = all", min=0),
    # 1 by measurement (issue 16: ycbv-like hybrid, trained detector, first 5 test images): verifier CPU
    # 3.87 -> 1.72 s per image at the same AR (0.454); icbin-like (5-9 instances per object) unchanged.
    Param("verify_per_instance", 1, "... and at most N x the image's instance count of the object (BOP 19 scores "
          "only the best inst_count estimates); 0 = no such cap", min=0),
    # 48 by measurement (issue 16: ycbv-like hybrid, demo seeds 0/1/2, first 10 test images): verifier
    # 2.00/3.04/1.32 -> 0.54/0.56/0.42 s per image, AR 0.402/0.733/0.803 -> 0.421/0.730/0.803.
    Param("views", 48, "viewpoints of a keypoint database built once per object, which ranks every symmetric pose "
          "without rendering it; 0 = no database: render max_symmetries representatives per hypothesis", min=0),
    # 1 by measurement (issue 16: ycbv-like hybrid, demo seeds 0/1/2, trained detectors, 20 test images, 2 worker
    # processes): AR 0.477/0.607/0.724 at 2 -> 0.474/0.599/0.736, verifier 0.35/0.49/0.38 -> 0.20/0.40/0.28 s per
    # image.
    Param("shortlist", 1, "with the database: render only its N best symmetric poses besides the input and decide "
          "from the renders; 0 = decide from the database alone", min=0),
    # off by measurement (ycbv-like hybrid, demo seeds 0/1/2, 10 test images): AR 0.421/0.730/0.803 ->
    # 0.419/0.730/0.822, verifier 0.54/0.56/0.42 -> 0.62/0.80/0.47 s per image.
    Param("climb", False, "with the database: then render the best pose's two nearest symmetric poses, while one "
          "of them wins (at most 3 times)"),
    Param("fallback", False, "with the database: when no shortlisted pose beats the input, render the "
          "representatives as without it"),
    Param("refine", True, "without the database: then render every symmetric pose of the best cell"),
    Param("reproj_tol_px", 5.0, "a match is consistent when it reprojects within max(this, ...) pixels", min=0),
    Param("reproj_tol", 0.03, "... this times the projected diameter", min=0, max=1),
    Param("crop_margin", 8, "pixels around the model's projection", min=0),
    Param("max_crop", 160, "longest crop side in pixels (larger crops are resized)", min=16),
    Param("border_px", 3, "keypoints this close (crop pixels) to the visible silhouette are no evidence", min=0),
    Param("support", 0.5, "... nor those closer than this times their size", min=0),
    Param("max_features", 0, "keypoints per crop; 0 = the detector's default", min=0),
    Param("sift_contrast", 0.02, "SIFT's contrastThreshold", above=0, max=1),
    Param("render_blur", 0.7, "Gaussian sigma (crop pixels) applied to renders, like the camera's blur", min=0),
    Param("symmetry_tolerance", 0.01, "times the diameter: symmetries found from the mesh", above=0, max=1),
    Param("threads", 0, "hypotheses resolved side by side on this many threads; 0 = torch's thread count "
          "(1 in a one-thread worker)", min=0, max=256),
)
FEATUREPOINT_DEFAULTS = FEATUREPOINT_PARAMS.defaults
