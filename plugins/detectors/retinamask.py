"""The ``retinamask`` detector: RetinaNet plus a mask branch (Fu et al., 2019), trained by posekit.

Train it with ``posekit train-detector --detector retinamask``; the network is
defined in :mod:`posekit.training.retinamask`, inference and parameters in
:mod:`posekit.plugins.detectors._common`.
"""
from __future__ import annotations

from ._common import RETINAMASK_PARAMS, LearnedDetector

__all__ = ["RetinaMaskDetector"]


class RetinaMaskDetector(LearnedDetector):
    """RetinaMask run by ONNX Runtime or torch; see :class:`LearnedDetector`."""

    name = "retinamask"
    architecture = "retinamask"
    params_spec = RETINAMASK_PARAMS
