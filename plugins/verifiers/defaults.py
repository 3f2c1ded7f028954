"""Default parameters of the ``featurepoint`` verifier (no heavy imports: the registry reads them)."""
from __future__ import annotations

from typing import Any

FEATUREPOINT_DEFAULTS: dict[str, Any] = {
    "detector": "auto",  # sift | orb | akaze; auto = SIFT when OpenCV has it, else ORB
    "ratio": 0.8,  # Lowe's ratio test
    "min_matches": 6,  # consistent matches the chosen symmetric pose needs
    "min_margin": 2,  # ... and how many more than the input pose has
    "max_symmetries": 24,  # symmetric poses rendered per hypothesis (the rest are scored from their cells)
    "reproj_tol_px": 4.0,  # a match is consistent when it reprojects within max(this,
    "reproj_tol": 0.03,  # ... this times the projected diameter) pixels
    "crop_margin": 8,  # pixels around the model's projection
    "max_crop": 160,  # longest crop side in pixels (larger crops are resized)
    "border_px": 3,  # rendered keypoints this close to the rendered silhouette are dropped
    "max_features": 0,  # keypoints per crop, 0 = the detector's default
    "sift_contrast": 0.04,  # SIFT's contrastThreshold
    "render_blur": 0.0,  # Gaussian sigma (crop pixels) applied to renders, like the camera's blur
    "symmetry_tolerance": 0.01,  # times the diameter, for symmetries found from the mesh
}
