"""The precomputed detector: contract, file formats BOP publishes, path resolution, errors."""
import json

import numpy as np
import pytest

from posekit import get_plugin
from posekit.datasets.writer import BopWriter, GtWrite
from posekit.datasets import BopDataset
from posekit.detections_io import mask_to_rle, write_detections
from posekit.errors import DatasetError
from posekit.plugins.detectors.precomputed import PrecomputedDetector
from posekit.testing import DetectorContract, box_model, box_scene_frame
from posekit.types import Detection, Pose


@pytest.fixture(scope="module")
def scene():
    return box_scene_frame()


@pytest.fixture(scope="module")
def det_file(tmp_path_factory, scene):
    frame, mask = scene
    path = tmp_path_factory.mktemp("dets") / "dets.json"
    write_detections(path, {frame.key: [Detection.from_mask(1, 0.8, mask)]}, {frame.key: 0.05})
    return path


class TestPrecomputedContract(DetectorContract):
    @pytest.fixture
    def detector(self, det_file):
        return get_plugin("detector", "precomputed", path=str(det_file))


def test_returns_the_file_detections(det_file, scene):
    frame, mask = scene
    det = PrecomputedDetector(path=str(det_file))
    (d,) = det.detect(frame)
    assert d.obj_id == 1 and d.score == 0.8
    np.testing.assert_array_equal(d.mask, mask)
    assert det.times == {frame.key: 0.05}
    other = type(frame)(3, 4, frame.camera, frame.rgb, frame.depth)
    assert det.detect(other) == []


def test_bop_style_file_with_both_rle_forms_and_clipped_scores(tmp_path, scene):
    frame, mask = scene
    # Uncompressed RLE: column-major run lengths, written here with numpy.
    flat = mask.T.ravel().astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    runs = np.diff(np.concatenate([[0], change, [flat.size]])).tolist()
    if flat[0]:
        runs = [0] + runs
    h, w = mask.shape
    entries = [
        {"scene_id": 0, "image_id": 0, "category_id": 1, "score": 1.003, "bbox": [0, 0, 1, 1],
         "segmentation": mask_to_rle(mask), "time": 0.2},
        {"scene_id": 0, "image_id": 0, "category_id": 1, "score": -0.002, "bbox": [0, 0, 1, 1],
         "segmentation": {"size": [h, w], "counts": runs}, "time": 0.2},
    ]
    path = tmp_path / "bop.json"
    path.write_text(json.dumps(entries))
    a, b = PrecomputedDetector(path=str(path)).detect(frame)
    assert (a.score, b.score) == (1.0, 0.0)
    np.testing.assert_array_equal(a.mask, mask)
    np.testing.assert_array_equal(b.mask, mask)
    assert len(PrecomputedDetector(path=str(path), min_score=0.5).detect(frame)) == 1


def _mini_split(root, frame, mask, images=(0,)):
    """A one-scene BOP dataset at ``root`` whose test images ``images`` are ``frame`` with one box."""
    writer = BopWriter(root)
    writer.write_models({1: box_model(1).mesh})
    with writer.scene("test", 0) as sw:
        for im in images:
            sw.add_image(im, frame.rgb, frame.depth, frame.camera, 1.0,
                         [GtWrite(1, Pose(np.eye(3), np.array([0, 0, 500.0])), mask, mask)])
    return BopDataset(root).split("test")


def test_setup_resolves_placeholders_and_dataset_relative_path(tmp_path, scene):
    frame, mask = scene
    root = tmp_path / "mini"
    split = _mini_split(root, frame, mask)
    write_detections(root / "detections" / "cnos_mini-test.json", {(0, 0): [Detection.from_mask(1, 0.6, mask)]})
    det = PrecomputedDetector(path="detections/cnos_{dataset}-{split}.json")
    det.setup(split)
    assert det.resolve_path(split) == root / "detections" / "cnos_mini-test.json"
    assert [d.score for d in det.detect(frame)] == [0.6]


def test_errors_name_file_and_entry(tmp_path, scene):
    frame, _ = scene
    with pytest.raises(DatasetError, match="not found"):
        PrecomputedDetector(path=str(tmp_path / "missing.json")).detect(frame)
    with pytest.raises(DatasetError, match="'path'"):
        PrecomputedDetector().detect(frame)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"scene_id": 0, "image_id": 0, "category_id": 1, "score": 0.5}]))
    with pytest.raises(DatasetError, match=r"bad.json: entry 0: missing key 'segmentation'"):
        PrecomputedDetector(path=str(bad)).detect(frame)


def test_a_detection_of_the_wrong_size_is_dropped_and_named(tmp_path, scene):
    frame, mask = scene
    small = tmp_path / "small.json"
    good = Detection.from_mask(1, 0.7, mask)
    write_detections(small, {frame.key: [Detection.from_mask(1, 0.5, np.ones((4, 5), bool)), good]})
    det = PrecomputedDetector(path=str(small))
    kept = det.detect(frame)
    assert [d.score for d in kept] == [0.7]
    assert np.array_equal(kept[0].mask, mask)
    assert len(det.dropped) == 1
    reason, message = det.dropped[0]
    assert reason == "mask of wrong size"
    assert "small.json: entry 0" in message and "mask is 5x4" in message and "320x240" in message


def test_a_file_of_other_images_is_refused_at_setup(tmp_path, scene):
    """Detections of another dataset (or split) gave every image no detection and no pose, silently."""
    frame, mask = scene
    split = _mini_split(tmp_path / "mini", frame, mask, images=(0, 1))
    other = tmp_path / "lmo_dets.json"
    write_detections(other, {(2, 0): [Detection.from_mask(1, 0.6, mask)], (2, 3): [Detection.from_mask(1, 0.5, mask)]})
    with pytest.raises(DatasetError, match=r"lmo_dets.json: none of its detections is of a target image of "
                                           r"mini/test: it has images 2/0, 2/3, \.\.\. \(scene/image\), the split 0/0, "
                                           r"0/1, \.\.\.: detections of another dataset or split\?"):
        PrecomputedDetector(path=str(other)).setup(split)
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    with pytest.raises(DatasetError, match=r"empty.json: the file has no detections"):
        PrecomputedDetector(path=str(empty)).setup(split)
    some = tmp_path / "some.json"  # covering one of the two images: kept, the other gets none
    write_detections(some, {(0, 1): [Detection.from_mask(1, 0.6, mask)]})
    det = PrecomputedDetector(path=str(some))
    det.setup(split)
    assert det.detect(frame) == []  # frame is image 0/0
