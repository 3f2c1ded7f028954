"""Evaluation: BOP 19 pose errors (VSD, MSSD, MSPD), average recall, detection mAP.

Heavy dependencies (open3d for rendering, faster-coco-eval) load only when a
function that needs them runs.
"""
from __future__ import annotations

from .detection import DetectionScores, detection_map, split_detection_map
from .evaluate import EvalResult, core_average, evaluate, time_per_image
from .pose_errors import mspd_matrix, mssd_matrix, vsd_errors
from .recall import greedy_match

__all__ = [
    "DetectionScores",
    "detection_map",
    "split_detection_map",
    "EvalResult",
    "evaluate",
    "core_average",
    "time_per_image",
    "mssd_matrix",
    "mspd_matrix",
    "vsd_errors",
    "greedy_match",
]
