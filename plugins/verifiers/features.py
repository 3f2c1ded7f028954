"""Feature points (OpenCV SIFT, ORB or AKAZE) and ratio-test matching, vectorised with numpy."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from posekit.errors import PluginError

from .defaults import FEATUREPOINT_PARAMS

__all__ = ["FEATURE_DETECTORS", "Features", "make_detector", "detect_features", "describe_at", "distances",
           "ratio_matches", "agreement", "pair_distances"]

#: Names the ``detector`` parameter accepts ("auto": SIFT when this OpenCV has it, else ORB).
FEATURE_DETECTORS = FEATUREPOINT_PARAMS["detector"].choices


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


@dataclass(frozen=True)
class Features:
    """Keypoints of one image: positions, descriptors, and what re-describing them elsewhere needs.

    Attributes:
        pts: (N, 2) float64 positions (x, y) in the image's pixels.
        desc: (N, D) descriptors (float32 for SIFT, packed uint8 for binary ones), None when N = 0.
        shape: (N, 3) float64 size (px), angle (degrees) and octave (OpenCV's packed int) of each keypoint.
    """

    pts: np.ndarray
    desc: np.ndarray | None
    shape: np.ndarray

    def __len__(self) -> int:
        return len(self.pts)

    def subset(self, keep: np.ndarray) -> Features:
        """The keypoints where ``keep`` (N,) bool is True."""
        if keep.all():
            return self
        if not keep.any():
            return _no_features()
        return Features(self.pts[keep], self.desc[keep], self.shape[keep])


def _no_features() -> Features:
    return Features(np.zeros((0, 2)), None, np.zeros((0, 3)))


def detect_features(detector: Any, gray: np.ndarray, mask: np.ndarray) -> Features:
    """Keypoints and descriptors inside ``mask`` of a gray (h, w) uint8 image; ``mask`` (h, w) bool."""
    if not mask.any():
        return _no_features()
    kps, desc = detector.detectAndCompute(gray, mask.astype(np.uint8) * 255)
    if desc is None or not kps:
        return _no_features()
    pts = np.array([kp.pt for kp in kps], np.float64).reshape(-1, 2)
    shape = np.array([(kp.size, kp.angle, kp.octave) for kp in kps], np.float64).reshape(-1, 3)
    return Features(pts, desc, shape)


def describe_at(detector: Any, gray: np.ndarray, pts: np.ndarray, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Descriptors of a gray image at given positions, with given keypoint shapes (one pyramid for all).

    Args:
        pts: (N, 2) positions (x, y) in pixels; shape: (N, 3) size, angle, octave (as :class:`Features`).

    Returns:
        (N, D) descriptors (rows of zeros where none could be computed) and (N,) bool: computed.
    """
    h, w = gray.shape
    n = len(pts)
    pts = np.asarray(pts, np.float64).reshape(n, 2)
    idx = np.flatnonzero((pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] <= h - 1))
    kps = [cv2.KeyPoint(float(pts[i, 0]), float(pts[i, 1]), float(shape[i, 0]), float(shape[i, 1]), 0.0,
                        int(shape[i, 2]), int(i)) for i in idx]
    ok = np.zeros(n, bool)
    if not kps:
        return np.zeros((n, 0)), ok
    out, desc = detector.compute(gray, kps)
    if desc is None or not out:
        return np.zeros((n, 0)), ok
    rows = np.array([kp.class_id for kp in out], np.int64)
    full = np.zeros((n, desc.shape[1]), desc.dtype)
    full[rows] = desc
    ok[rows] = True
    return full, ok


def agreement(a: np.ndarray, b: np.ndarray, reference: np.ndarray, ratio: float, binary: bool) -> np.ndarray:
    """(N,) in [0, 1]: how well descriptor a_i agrees with b_i, relative to a typical distance.

    ``1 - d(a_i, b_i) / (ratio * reference_i)``, clipped at 0, where ``reference_i`` is
    a_i's median distance to unrelated descriptors (the other image's keypoints):
    a ratio test against the typical distance instead of the second-nearest one.
    """
    if len(a) == 0:
        return np.zeros(0)
    d = pair_distances(a, b, binary)
    return np.clip(1.0 - d / np.maximum(ratio * reference, 1e-9), 0.0, 1.0)


def pair_distances(a: np.ndarray, b: np.ndarray, binary: bool) -> np.ndarray:
    """(N,) distances between rows a_i and b_i (L2, or Hamming for packed binary descriptors)."""
    if binary:
        return np.unpackbits(np.bitwise_xor(a, b), axis=1).sum(axis=1).astype(np.float64)
    return np.linalg.norm(a.astype(np.float64) - b.astype(np.float64), axis=1)


def distances(query: np.ndarray, train: np.ndarray, binary: bool, squared: bool = False) -> np.ndarray:
    """(Nq, Nt) descriptor distances: L2, or Hamming for binary (uint8-packed) descriptors.

    ``squared``: L2 distances squared (the same order, without the square roots); Hamming stays as it is.
    """
    if binary:
        a = np.unpackbits(query, axis=1).astype(np.float32)
        b = np.unpackbits(train, axis=1).astype(np.float32)
        return a.sum(1)[:, None] + b.sum(1)[None] - 2.0 * (a @ b.T)
    a, b = np.asarray(query, np.float32), np.asarray(train, np.float32)  # no copies of float32 descriptors
    sq = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * (a @ b.T)
    np.maximum(sq, 0.0, out=sq)
    return sq if squared else np.sqrt(sq, out=sq)


def ratio_matches(d: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Lowe's ratio test: each query descriptor's nearest train descriptor, when clearly nearer than the second.

    Args:
        d: (Nq, Nt) descriptor distances (see :func:`distances`).

    Returns:
        (M,) query indices and (M,) train indices of the accepted matches.
    """
    empty = np.zeros(0, np.int64)
    if d.shape[0] == 0 or d.shape[1] < 2:
        return empty, empty
    two = np.argpartition(d, 1, axis=1)[:, :2]
    d2 = np.take_along_axis(d, two, axis=1)
    order = np.argsort(d2, axis=1)
    nearest = np.take_along_axis(two, order[:, :1], axis=1)[:, 0]
    d_sorted = np.take_along_axis(d2, order, axis=1)
    ok = d_sorted[:, 0] < ratio * d_sorted[:, 1]
    return np.flatnonzero(ok), nearest[ok]
