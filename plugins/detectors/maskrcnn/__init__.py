"""The ``maskrcnn`` detector: torchvision's Mask R-CNN with an FPN, trained by posekit.

This package is the whole architecture: the registration record (:func:`record`,
yielded by posekit's ``posekit_plugins`` hook like a third party's), the network
builder and export head (:mod:`.model`) and the detector plugin (:mod:`.detector`).
Importing it is light: torch loads with :mod:`.model`.
"""
from __future__ import annotations

from posekit.hookspecs import PluginRecord, Trainable
from posekit.plugins.detectors.learned import LEARNED_PARAMS

__all__ = ["PARAMS", "TRAINABLE", "record"]

PARAMS = LEARNED_PARAMS
#: P2-P5 from the backbone, P6 max-pooled from P5 (as torchvision's LastLevelMaxPool).
#: The reference epoch cost: the selector's others are relative to it.
TRAINABLE = Trainable("posekit.plugins.detectors.maskrcnn.model:ARCHITECTURE", levels=(2, 6), epoch_cost=1.0)


def record() -> PluginRecord:
    """The detector's registration record, with its training capability."""
    return PluginRecord(
        name="maskrcnn",
        kind="detector",
        factory="posekit.plugins.detectors.maskrcnn.detector:MaskRCNNDetector",
        summary="Mask R-CNN (torchvision, FPN) trained by `posekit train-detector`; ONNX Runtime or torch",
        params=PARAMS,
        trainable=TRAINABLE,
    )
