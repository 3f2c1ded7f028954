"""The retinamask detector plugin: contract tests and loading on a tiny trained model."""
from __future__ import annotations

from tests.plugins.detectors.learned import LearnedDetectorTests


class TestRetinaMask(LearnedDetectorTests):
    detector_name = "retinamask"
