"""The ``retinamask`` detector plugin: a trained RetinaMask run by ONNX Runtime or torch."""
from __future__ import annotations

from posekit.plugins.detectors.learned import LearnedDetector

from . import PARAMS

__all__ = ["RetinaMaskDetector"]


class RetinaMaskDetector(LearnedDetector):
    """RetinaMask; see :class:`~posekit.plugins.detectors.learned.LearnedDetector`."""

    name = "retinamask"
    params_spec = PARAMS
