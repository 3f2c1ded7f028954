"""The example plugin runs posekit's detector contract, as any plugin should."""
import pytest

from posekit.testing import DetectorContract, box_scene_frame
from posekit_example_detector.detector import DepthBlobDetector


class TestDepthBlobDetector(DetectorContract):
    @pytest.fixture
    def detector(self):
        return DepthBlobDetector(obj_id=1, min_height_mm=8.0, min_area_px=150, seed=0)


def test_finds_the_box():
    frame, mask = box_scene_frame()
    dets = DepthBlobDetector(obj_id=1, min_height_mm=8.0, min_area_px=150, seed=0).detect(frame)
    assert len(dets) == 1
    iou = (dets[0].mask & mask).sum() / (dets[0].mask | mask).sum()
    assert iou > 0.9
