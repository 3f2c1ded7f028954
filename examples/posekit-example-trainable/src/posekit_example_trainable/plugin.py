"""Registration: posekit finds this module through the ``posekit`` entry point.

Importing it is light (no torch): the record is data, the architecture a
``"module:attr"`` imported only when a network is built or exported.
"""
import posekit
from posekit.plugins.detectors.learned import LEARNED_PARAMS

#: The network builds FPN levels P3-P5 from MobileNetV3's strides 8, 16, 32 and P6 by
#: max-pooling; an epoch costs about 0.8 of posekit's Mask R-CNN at the quick setting.
TRAINABLE = posekit.Trainable("posekit_example_trainable.model:ARCHITECTURE", levels=(3, 6), epoch_cost=0.8,
                              backbones=("mobilenet_v3_large",))


@posekit.hookimpl
def posekit_plugins():
    yield posekit.PluginRecord(
        name="maskrcnn-mobilenet",
        kind="detector",
        factory="posekit_example_trainable.detector:MobileNetMaskRCNN",
        summary="example trainable plugin: Mask R-CNN on a MobileNetV3-Large FPN (random init)",
        params=LEARNED_PARAMS,
        trainable=TRAINABLE,
    )
