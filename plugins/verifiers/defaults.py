"""Default parameters of the ``featurepoint`` verifier (no heavy imports: the registry reads them)."""
from __future__ import annotations

from typing import Any

FEATUREPOINT_DEFAULTS: dict[str, Any] = {
    "detector": "auto",  # sift | orb | akaze; auto = SIFT when OpenCV has it, else ORB
    "matching": "both",  # ratio (ratio-test matches) | guided (descriptors at predicted positions) | both
    "ratio": 0.9,  # Lowe's ratio test
    "guided_ratio": 0.7,  # guided match: descriptor distance under this times its median to unrelated ones
    "min_matches": 4,  # consistent matches the chosen symmetric pose needs
    "min_margin": 2.0,  # ... and how much more soft-count than the input pose has
    "max_symmetries": 24,  # symmetric poses rendered per hypothesis (the rest are scored from their cells)
    "max_per_object": 3,  # resolve only the best N hypotheses of each object per image (0: all); the rest pass
    "refine": True,  # then render every symmetric pose of the best cell
    "reproj_tol_px": 5.0,  # a match is consistent when it reprojects within max(this,
    "reproj_tol": 0.03,  # ... this times the projected diameter) pixels
    "crop_margin": 8,  # pixels around the model's projection
    "max_crop": 160,  # longest crop side in pixels (larger crops are resized)
    "border_px": 3,  # keypoints this close (crop px) to the visible silhouette are no evidence,
    "support": 0.5,  # ... nor those closer than this times their size (their descriptors see the background)
    "max_features": 0,  # keypoints per crop, 0 = the detector's default
    "sift_contrast": 0.02,  # SIFT's contrastThreshold
    "render_blur": 0.7,  # Gaussian sigma (crop pixels) applied to renders, like the camera's blur
    "symmetry_tolerance": 0.01,  # times the diameter: symmetries found from the mesh; same-as-texture-aware test
}
