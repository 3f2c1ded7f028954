"""The ``maskrcnn`` detector: torchvision's Mask R-CNN with an FPN, trained by posekit.

Train it with ``posekit train-detector --detector maskrcnn``; the network is
defined in :mod:`posekit.training.models`, inference and parameters in
:mod:`posekit.plugins.detectors._common`.
"""
from __future__ import annotations

from ._common import MASKRCNN_PARAMS, LearnedDetector

__all__ = ["MaskRCNNDetector"]


class MaskRCNNDetector(LearnedDetector):
    """Mask R-CNN (He et al., 2017) run by ONNX Runtime or torch; see :class:`LearnedDetector`."""

    name = "maskrcnn"
    architecture = "maskrcnn"
    params_spec = MASKRCNN_PARAMS
