"""Feature points (OpenCV SIFT, ORB or AKAZE) and ratio-test matching, vectorised with numpy."""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from posekit.errors import PluginError

__all__ = ["FEATURE_DETECTORS", "make_detector", "detect_features", "ratio_matches"]

#: Names the ``detector`` parameter accepts ("auto": SIFT when this OpenCV has it, else ORB).
FEATURE_DETECTORS = ("auto", "sift", "orb", "akaze")


def make_detector(name: str, max_features: int = 0, contrast: float = 0.04) -> tuple[Any, bool]:
    """An OpenCV feature detector-descriptor and whether its descriptors are binary (Hamming).

    Args:
        name: one of :data:`FEATURE_DETECTORS`.
        max_features: keep at most this many keypoints per image (0: SIFT keeps all, ORB 500).
        contrast: SIFT's contrastThreshold (lower finds more keypoints on faint texture).
    """
    name = name.lower()
    if name == "auto":
        name = "sift" if hasattr(cv2, "SIFT_create") else "orb"
    if name == "sift" and hasattr(cv2, "SIFT_create"):
        return cv2.SIFT_create(nfeatures=int(max_features), contrastThreshold=float(contrast)), False
    if name == "orb":
        # Small patches: crops of small objects are only ~100 px wide, and ORB drops keypoints
        # within edgeThreshold of the border.
        return cv2.ORB_create(nfeatures=int(max_features) or 500, edgeThreshold=15, patchSize=15,
                              fastThreshold=10), True
    if name == "akaze" and hasattr(cv2, "AKAZE_create"):
        return cv2.AKAZE_create(), True
    if name in FEATURE_DETECTORS:
        have = [n for n, f in (("sift", "SIFT_create"), ("orb", "ORB_create"), ("akaze", "AKAZE_create"))
                if hasattr(cv2, f)]
        raise PluginError(f"featurepoint verifier: detector {name!r} is not in this OpenCV build "
                          f"({cv2.__version__}); use one of: {', '.join(have)}")
    raise PluginError(f"featurepoint verifier: unknown detector {name!r}; use one of: {', '.join(FEATURE_DETECTORS)}")


def detect_features(detector: Any, gray: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Keypoints inside ``mask`` of a gray image.

    Args:
        gray: (h, w) uint8 image.
        mask: (h, w) bool; keypoints are detected only where it is True.

    Returns:
        (N, 2) float64 keypoint positions (x, y) in the image's pixels, and the (N, D)
        descriptors (None when there are none).
    """
    if not mask.any():
        return np.zeros((0, 2)), None
    kps, desc = detector.detectAndCompute(gray, mask.astype(np.uint8) * 255)
    if desc is None or not kps:
        return np.zeros((0, 2)), None
    pts = np.array([kp.pt for kp in kps], np.float64).reshape(-1, 2)
    return pts, desc


def _distances(query: np.ndarray, train: np.ndarray, binary: bool) -> np.ndarray:
    """(Nq, Nt) descriptor distances: L2, or Hamming for binary (uint8-packed) descriptors."""
    if binary:
        a = np.unpackbits(query, axis=1).astype(np.float32)
        b = np.unpackbits(train, axis=1).astype(np.float32)
        return a.sum(1)[:, None] + b.sum(1)[None] - 2.0 * (a @ b.T)
    a, b = query.astype(np.float32), train.astype(np.float32)
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * (a @ b.T)
    return np.sqrt(np.maximum(sq, 0.0))


def ratio_matches(query: np.ndarray | None, train: np.ndarray | None, ratio: float,
                  binary: bool) -> tuple[np.ndarray, np.ndarray]:
    """Lowe's ratio test: each query descriptor's nearest train descriptor, when clearly nearer than the second.

    Returns:
        (M,) query indices and (M,) train indices of the accepted matches.
    """
    empty = np.zeros(0, np.int64)
    if query is None or train is None or len(query) == 0 or len(train) < 2:
        return empty, empty
    d = _distances(query, train, binary)
    two = np.argpartition(d, 1, axis=1)[:, :2]
    d2 = np.take_along_axis(d, two, axis=1)
    order = np.argsort(d2, axis=1)
    nearest = np.take_along_axis(two, order[:, :1], axis=1)[:, 0]
    d_sorted = np.take_along_axis(d2, order, axis=1)
    ok = d_sorted[:, 0] < ratio * d_sorted[:, 1]
    return np.flatnonzero(ok), nearest[ok]
