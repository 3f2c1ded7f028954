"""BOP default-detection JSON: RLE encoding checked by hand, round trip, both RLE forms, errors."""
import json

import numpy as np
import pytest

from posekit.detections_io import (
    mask_to_rle,
    read_detection_records,
    read_detections,
    rle_to_mask,
    write_detections,
)
from posekit.errors import DatasetError
from posekit.types import Detection


def small_mask():
    m = np.zeros((4, 5), bool)
    m[1:3, 2:4] = True
    return m


def test_rle_by_hand():
    # Column-major runs of the 4x5 mask: 9 zeros, 2 ones, 2 zeros, 2 ones, 5 zeros. COCO's string
    # codes each run as chr(48 + x), from the 4th run on x = run - the run two before: 9 2 2 (2-2) (5-2).
    rle = mask_to_rle(small_mask())
    assert rle == {"size": [4, 5], "counts": "92203"}
    np.testing.assert_array_equal(rle_to_mask(rle), small_mask())
    # The uncompressed form of the same mask, written by hand from its column-major runs.
    uncompressed = {"size": [4, 5], "counts": [9, 2, 2, 2, 5]}
    np.testing.assert_array_equal(rle_to_mask(uncompressed), small_mask())


def test_rle_random_round_trip():
    rng = np.random.default_rng(0)
    m = rng.random((37, 53)) > 0.6
    np.testing.assert_array_equal(rle_to_mask(mask_to_rle(m)), m)
    assert not rle_to_mask(mask_to_rle(np.zeros((3, 3), bool))).any()


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    m1, m2 = rng.random((30, 40)) > 0.5, rng.random((30, 40)) > 0.7
    dets = {(1, 0): [Detection(3, 0.75, m1, (1.0, 2.0, 30.0, 20.0)), Detection.from_mask(5, 0.5, m2)], (2, 7): []}
    path = tmp_path / "dets.json"
    write_detections(path, dets, times={(1, 0): 0.125})
    raw = json.loads(path.read_text())
    assert [e["category_id"] for e in raw] == [3, 5]
    assert set(raw[0]) == {"scene_id", "image_id", "category_id", "score", "bbox", "segmentation", "time"}
    assert raw[0]["time"] == 0.125 and raw[0]["bbox"] == [1.0, 2.0, 30.0, 20.0]
    back, times = read_detections(path)
    assert set(back) == {(1, 0)} and times == {(1, 0): 0.125}
    (a, b) = back[(1, 0)]
    assert (a.obj_id, a.score, a.bbox_xywh) == (3, 0.75, (1.0, 2.0, 30.0, 20.0))
    np.testing.assert_array_equal(a.mask, m1)
    np.testing.assert_array_equal(b.mask, m2)
    assert b.bbox_xywh == dets[(1, 0)][1].bbox_xywh


def entry(**kw):
    e = {"scene_id": 1, "image_id": 2, "category_id": 4, "score": 0.5, "bbox": [2, 1, 2, 2],
         "segmentation": {"size": [4, 5], "counts": [9, 2, 2, 2, 5]}, "time": 0.3}
    e.update(kw)
    return e


def test_uncompressed_counts_and_score_clipping(tmp_path):
    path = tmp_path / "d.json"
    path.write_text(json.dumps([entry(score=1.02), entry(score=-0.01, time=0.4)]))
    dets, times = read_detections(path)
    assert [d.score for d in dets[(1, 2)]] == [1.0, 0.0]
    assert times[(1, 2)] == 0.4
    np.testing.assert_array_equal(dets[(1, 2)][0].mask, small_mask())


@pytest.mark.parametrize("bad, message", [
    ({"score": 3.0}, "score must be in"),
    ({"bbox": [0, 0, -1, 2]}, "bbox"),
    ({"segmentation": {"size": [4, 5], "counts": [9, 2]}}, "sum to"),
    ({"segmentation": {"counts": "abc"}}, "size"),
])
def test_malformed_entry_names_file_and_entry(tmp_path, bad, message):
    path = tmp_path / "d.json"
    path.write_text(json.dumps([entry(), entry(**bad)]))
    with pytest.raises(DatasetError, match=message) as info:
        read_detections(path)
    assert f"{path}: entry 1" in str(info.value)


def test_missing_key_and_bad_json(tmp_path):
    path = tmp_path / "d.json"
    e = entry()
    del e["score"]
    path.write_text(json.dumps([e]))
    with pytest.raises(DatasetError, match=r"entry 0: missing key 'score'"):
        read_detections(path)
    path.write_text("[{")
    with pytest.raises(DatasetError, match="malformed JSON"):
        read_detections(path)
    path.write_text("{}")
    with pytest.raises(DatasetError, match="JSON list"):
        read_detections(path)
    with pytest.raises(DatasetError, match="not found"):
        read_detections(tmp_path / "missing.json")


def test_corrupt_compressed_rle_fails_on_decode_naming_entry(tmp_path):
    path = tmp_path / "d.json"
    path.write_text(json.dumps([entry(segmentation={"size": [4, 5], "counts": "zzzz"})]))
    records, _ = read_detection_records(path)
    with pytest.raises(DatasetError, match=r"entry 0: bad segmentation"):
        records[(1, 2)][0].decode()
