"""The oracle detector: contract, GT masks returned as written, visibility filter, errors."""
from __future__ import annotations

import numpy as np
import pytest

from posekit import get_plugin
from posekit.datasets import BopDataset
from posekit.datasets.writer import BopWriter, GtWrite
from posekit.errors import PluginError
from posekit.plugins.detectors.oracle import OracleDetector
from posekit.testing import CAMERA, DetectorContract, box_model, box_scene_frame
from posekit.types import Frame, Pose

H, W = CAMERA.height, CAMERA.width


def rect(y0, y1, x0, x1) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """A tiny test split: scene 0 image 0 with three instances (one hidden), scene 0 image 1 empty."""
    root = tmp_path_factory.mktemp("oracle") / "tiny"
    writer = BopWriter(root)
    writer.write_models({1: box_model(1).mesh, 2: box_model(2, (30.0, 30.0, 30.0)).mesh})
    writer.write_camera(CAMERA, 0.1)
    frame, mask = box_scene_frame()
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
    instances = [
        GtWrite(1, pose, mask, mask),  # fully visible
        GtWrite(2, pose, rect(0, 40, 0, 50), rect(0, 40, 0, 5)),  # 10 % visible
        GtWrite(2, pose, rect(100, 120, 0, 20), np.zeros((H, W), bool)),  # hidden
    ]
    with writer.scene("test", 0) as sw:
        sw.add_image(0, frame.rgb, frame.depth, CAMERA, 0.1, instances)
        sw.add_image(1, frame.rgb, frame.depth, CAMERA, 0.1, [])
    return BopDataset(root).split("test")


class TestOracleContract(DetectorContract):
    @pytest.fixture
    def detector(self, split):
        det = get_plugin("detector", "oracle")
        det.setup(split)
        return det

    @pytest.fixture
    def frames(self, split):
        return list(split.frames())

    @pytest.fixture
    def object_ids(self):
        return {1, 2}


def test_returns_the_visible_gt_masks(split):
    det = OracleDetector()
    det.setup(split)
    out = det.detect(split.frame(0, 0))
    assert [(d.obj_id, d.score) for d in out] == [(1, 1.0), (2, 1.0)]  # the hidden instance has no detection
    np.testing.assert_array_equal(out[0].mask, box_scene_frame()[1])
    np.testing.assert_array_equal(out[1].mask, rect(0, 40, 0, 5))
    assert out[1].bbox_xywh == (0.0, 0.0, 5.0, 40.0)
    assert det.detect(split.frame(0, 1)) == []


def test_min_visib_fract(split):
    det = get_plugin("detector", "oracle", min_visib_fract=0.2)
    det.setup(split)
    assert [d.obj_id for d in det.detect(split.frame(0, 0))] == [1]


def test_needs_setup_and_a_frame_of_its_split(split):
    frame = split.frame(0, 0)
    with pytest.raises(PluginError, match=r"setup\(split\)"):
        OracleDetector().detect(frame)
    det = OracleDetector()
    det.setup(split)
    stranger = Frame(5, 9, frame.camera, frame.rgb, frame.depth)
    with pytest.raises(PluginError, match="scene 5 image 9 is not in split 'test'"):
        det.detect(stranger)
