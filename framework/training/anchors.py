"""FPN levels and anchor sizes chosen from the object sizes of a training set.

As in the paper, the smallest and largest pyramid levels follow the sizes of the
training instances: level ``l`` (stride ``2**l`` pixels) carries anchors of
``ANCHOR_PER_STRIDE * 2**l * s`` pixels for the three scales ``s`` in
:data:`SCALES` and the three aspect ratios in :data:`ASPECT_RATIOS`. The lowest
level is the one holding the anchor nearest (in scale) to the 2nd percentile
of the instance sizes, the highest the one that covers the 98th percentile,
both within the range of levels the architecture can build (its record's
:attr:`~posekit.hookspecs.Trainable.levels`). RoIAlign may pool from a finer
level than the lowest anchor level (:attr:`AnchorPlan.pool_from`).

A level's anchors span 2/3 of an octave (4 * 2**l to 4 * 2**l * 2**(2/3) px),
so the boundary between levels l and l + 1 lies at 4 * 2**l * 2**(5/6), in the
middle of the gap between l's largest and l + 1's smallest anchor. Until
2026-12-23 it lay at 4 * 2**l * 2**0.5 (log2(size / 4) rounded to the nearest
level): an object of 22.6 px went to P3, whose smallest anchor (32 px) it
overlaps by an IoU of 0.5, under the RPN's positive threshold of 0.7, rather
than to P2, whose largest (25.4 px) it overlaps by 0.79. The RoI heads lost
P2 with it (docs/detectors.md: lmo-like at 400 x 300, val / test mask mAP@0.5
0.34 / 0.19 against 0.59 / 0.38).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SCALES", "ASPECT_RATIOS", "ANCHOR_PER_STRIDE", "AnchorPlan", "plan_anchors", "box_sizes"]

#: Three scales per level, one octave split in thirds.
SCALES = (1.0, 2.0 ** (1.0 / 3.0), 2.0 ** (2.0 / 3.0))
#: Height / width ratios of the anchors.
ASPECT_RATIOS = (0.5, 1.0, 2.0)
#: Smallest anchor of a level, in units of the level's stride (RetinaNet's 32 px at P3).
ANCHOR_PER_STRIDE = 4.0
_DEFAULT_SIZES = (32.0, 256.0)


@dataclass(frozen=True)
class AnchorPlan:
    """Pyramid levels and their anchors.

    Attributes:
        levels: consecutive pyramid levels, e.g. (3, 4, 5); level l has stride 2**l px.
        sizes: per level, the three anchor sizes in pixels (square-root of the area).
        size_range: the 2nd and 98th percentile instance sizes the plan was made for, px.
        pool_from: a level below ``levels`` that RoIAlign should pool the smallest instances
            from (torchvision's level rule: a 224 px RoI on P4, one octave down per halving), or
            0 when that is the lowest anchor level.
    """

    levels: tuple[int, ...]
    sizes: tuple[tuple[float, ...], ...]
    size_range: tuple[float, float]
    pool_from: int = 0

    def as_dict(self) -> dict:
        return {"levels": list(self.levels), "sizes": [list(s) for s in self.sizes],
                "size_range": list(self.size_range), "aspect_ratios": list(ASPECT_RATIOS),
                "pool_from": self.pool_from}


def box_sizes(boxes_xyxy: np.ndarray) -> np.ndarray:
    """(N,) instance sizes sqrt(w * h) in pixels of (N, 4) boxes (x0, y0, x1, y1)."""
    b = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    return np.sqrt(np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None))


def plan_anchors(sizes: np.ndarray, level_range: tuple[int, int]) -> AnchorPlan:
    """Choose the pyramid levels covering ``sizes``.

    Args:
        sizes: (N,) instance sizes in pixels at the network's input size
            (empty: torchvision's default range 32-256 px).
        level_range: (lowest, highest) level the network can build, e.g. Mask R-CNN's
            (2, 6): P2-P5 from the backbone and P6 by max-pooling; the lowest is at most 5.

    Returns:
        The plan: lowest level floor(log2(p2 / 4) + 1/6) (the one with the anchor
        nearest to the 2nd percentile), highest level whose largest anchor reaches
        the 98th percentile, both within ``level_range`` (the lowest also at most
        P5, so RoI pooling has a backbone map); the level RoIAlign should pool the
        smallest instances from, where that is below the lowest.
    """
    lo_bound, hi_bound = (int(v) for v in level_range)
    s = np.asarray(sizes, dtype=np.float64)
    s = s[np.isfinite(s) & (s > 0)]
    s_lo, s_hi = (float(np.percentile(s, 2)), float(np.percentile(s, 98))) if len(s) else _DEFAULT_SIZES
    # The lowest level must be one the backbone produces, so RoI pooling has a map.
    lowest = int(np.clip(math.floor(math.log2(s_lo / ANCHOR_PER_STRIDE) + 1.0 / 6.0 + 1e-9), lo_bound,
                                min(5, hi_bound)))
    highest = int(np.clip(math.ceil(math.log2(s_hi / ANCHOR_PER_STRIDE) - 2.0 / 3.0 - 1e-9), lowest, hi_bound))
    levels = tuple(range(lowest, highest + 1))
    # torchvision's MultiScaleRoIAlign puts a RoI of size s on level floor(4 + log2(s / 224)), clamped to the
    # levels it is given; without a finer map, small RoIs are pooled from a few cells of the lowest anchor level.
    pool = int(np.clip(math.floor(4 + math.log2(s_lo / 224.0) + 1e-6), lo_bound, lowest))
    sizes_out = tuple(tuple(round(ANCHOR_PER_STRIDE * 2.0**lv * sc, 3) for sc in SCALES) for lv in levels)
    return AnchorPlan(levels, sizes_out, (round(s_lo, 3), round(s_hi, 3)), pool if pool < lowest else 0)
