"""The detector plugin: posekit's learned detector (ONNX Runtime or torch) under this package's name."""
from posekit.plugins.detectors.learned import LEARNED_PARAMS, LearnedDetector


class MobileNetMaskRCNN(LearnedDetector):
    """Runs a model folder trained by ``posekit train-detector --detector maskrcnn-mobilenet``."""

    name = "maskrcnn-mobilenet"  # model folders' meta.json must name this architecture
    params_spec = LEARNED_PARAMS
