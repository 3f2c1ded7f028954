"""The ``maskrcnn`` detector plugin: a trained Mask R-CNN run by ONNX Runtime or torch."""
from __future__ import annotations

from posekit.plugins.detectors.learned import LearnedDetector

from . import PARAMS

__all__ = ["MaskRCNNDetector"]


class MaskRCNNDetector(LearnedDetector):
    """Mask R-CNN (He et al., 2017); see :class:`~posekit.plugins.detectors.learned.LearnedDetector`."""

    name = "maskrcnn"
    params_spec = PARAMS
