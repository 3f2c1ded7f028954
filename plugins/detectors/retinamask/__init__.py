"""The ``retinamask`` detector: RetinaNet plus a mask branch (Fu et al., 2019), trained by posekit.

This package is the whole architecture: the registration record (:func:`record`),
the network (:mod:`.network`), its builder and export head (:mod:`.model`) and the
detector plugin (:mod:`.detector`). Importing it is light: torch loads with
:mod:`.model`.
"""
from __future__ import annotations

from posekit.hookspecs import PluginRecord, Trainable
from posekit.plugins.detectors.learned import LEARNED_PARAMS

__all__ = ["PARAMS", "TRAINABLE", "record"]

#: RetinaNet's sigmoid (focal-loss) scores run lower than Mask R-CNN's softmax scores.
PARAMS = LEARNED_PARAMS.with_defaults(score_threshold=0.03)
#: P2-P5 from the backbone, P6-P7 by strided convolutions as RetinaNet's. An epoch costs
#: about 1.35 of Mask R-CNN's (CPU, quick setting: its dense head and focal loss over
#: every anchor, 35-44 s an epoch against 26-30 s).
TRAINABLE = Trainable("posekit.plugins.detectors.retinamask.model:ARCHITECTURE", levels=(2, 7), epoch_cost=1.35)


def record() -> PluginRecord:
    """The detector's registration record, with its training capability."""
    return PluginRecord(
        name="retinamask",
        kind="detector",
        factory="posekit.plugins.detectors.retinamask.detector:RetinaMaskDetector",
        summary="RetinaMask (RetinaNet + mask branch) trained by `posekit train-detector`; ONNX Runtime or torch",
        params=PARAMS,
        trainable=TRAINABLE,
    )
