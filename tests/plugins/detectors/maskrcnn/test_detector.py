"""The maskrcnn detector plugin: contract tests and loading on a tiny trained model."""
from __future__ import annotations

from tests.plugins.detectors.learned import LearnedDetectorTests


class TestMaskRCNN(LearnedDetectorTests):
    detector_name = "maskrcnn"
