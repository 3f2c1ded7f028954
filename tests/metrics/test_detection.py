"""Detection mAP at IoU 0.5: values worked out by hand from COCO's 101-point interpolation."""
import numpy as np
import pytest

from posekit.datasets.writer import BopWriter, GtWrite
from posekit.datasets import BopDataset
from posekit.metrics import detection_map, split_detection_map
from posekit.testing import box_model
from posekit.types import CameraIntrinsics, Detection, Pose

H, W = 60, 80


def rect(x0, y0, x1, y1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


A, B = rect(10, 10, 30, 30), rect(40, 20, 70, 50)


def det(obj, score, mask):
    return Detection.from_mask(obj, score, mask)


def test_perfect_predictions_score_one():
    gt = [[(1, A), (2, B)], [(1, B)]]
    pred = [[det(1, 0.9, A), det(2, 0.8, B)], [det(1, 0.7, B)]]
    s = detection_map(gt, pred)
    assert s.mask_map50 == pytest.approx(1.0) and s.box_map50 == pytest.approx(1.0)
    assert (s.n_images, s.n_gt, s.n_det) == (2, 3, 3)


def test_iou_below_half_scores_zero():
    # A shifted by 12 of its 20 px: IoU = 8*20 / (32*20) = 0.25 for mask and box alike.
    shifted = rect(22, 10, 42, 30)
    s = detection_map([[(1, A)]], [[det(1, 0.9, shifted)]])
    assert s.mask_map50 == 0.0 and s.box_map50 == 0.0


def test_iou_just_above_half_counts():
    # Shift by 6 px: IoU = 14 / 26 = 0.54 > 0.5.
    s = detection_map([[(1, A)]], [[det(1, 0.9, rect(16, 10, 36, 30))]])
    assert s.mask_map50 == pytest.approx(1.0)


def test_hand_computed_ap_with_a_false_positive_between():
    # Ranked TP, FP, TP over 2 GT: precision 1 up to recall 0.5, then 2/3 up to 1.
    # 101-point AP = (51 * 1 + 50 * 2/3) / 101.
    fp = rect(0, 45, 10, 60)
    s = detection_map([[(1, A), (1, B)]], [[det(1, 0.9, A), det(1, 0.8, fp), det(1, 0.7, B)]])
    assert s.mask_map50 == pytest.approx((51 + 50 * 2 / 3) / 101)
    assert s.box_map50 == pytest.approx((51 + 50 * 2 / 3) / 101)


def test_false_positive_in_an_image_without_gt():
    # Image 2 has no GT; its detection (highest score) is ranked first: FP then TP.
    # precision at recall 1 is 1/2 -> AP = 0.5 at every recall threshold.
    s = detection_map([[(1, A)], []], [[det(1, 0.5, A)], [det(1, 0.9, B)]])
    assert s.mask_map50 == pytest.approx(0.5)


def test_classes_and_class_agnostic():
    # The right mask with the wrong object id: a miss per class, a hit class-agnostic.
    gt, pred = [[(1, A)]], [[det(2, 0.9, A)]]
    assert detection_map(gt, pred).mask_map50 == 0.0
    assert detection_map(gt, pred, class_agnostic=True).mask_map50 == pytest.approx(1.0)


def test_mean_over_classes():
    # Class 1 found (AP 1), class 2 missed (AP 0): mAP = 0.5.
    s = detection_map([[(1, A), (2, B)]], [[det(1, 0.9, A)]])
    assert s.mask_map50 == pytest.approx(0.5)


def test_masks_and_boxes_differ():
    # An L-shaped detection whose box is A's box: mask IoU = (100 + 100 - 25) / 400 = 0.44, box IoU 1.
    l_shape = rect(10, 10, 30, 15) | rect(10, 10, 15, 30)
    s = detection_map([[(1, A)]], [[Detection(1, 0.9, l_shape, (10.0, 10.0, 20.0, 20.0))]])
    assert s.mask_map50 == 0.0 and s.box_map50 == pytest.approx(1.0)


def test_ignore_regions_neither_count_nor_penalise():
    s = detection_map([[(1, A), (1, B, True)]], [[det(1, 0.9, A), det(1, 0.95, B)]])
    assert s.mask_map50 == pytest.approx(1.0) and s.n_gt == 1


def test_no_gt_is_zero():
    assert detection_map([[]], [[]]).mask_map50 == 0.0
    s = detection_map([[]], [[det(1, 0.9, A)]])
    assert (s.mask_map50, s.box_map50, s.n_gt, s.n_det) == (0.0, 0.0, 0, 1)


def test_length_mismatch():
    with pytest.raises(ValueError, match="images"):
        detection_map([[]], [])


def test_split_detection_map_reads_mask_visib(tmp_path):
    cam = CameraIntrinsics(100.0, 100.0, W / 2 - 0.5, H / 2 - 0.5, W, H)
    writer = BopWriter(tmp_path / "ds")
    writer.write_models({1: box_model(1).mesh})
    empty = np.zeros((H, W), bool)
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
    with writer.scene("test", 1) as scene:
        scene.add_image(0, np.zeros((H, W, 3), np.uint8), np.full((H, W), 500.0), cam, 1.0,
                        [GtWrite(1, pose, A, A), GtWrite(1, pose, B, empty)])  # 2nd instance fully occluded
    split = BopDataset(tmp_path / "ds").split("test")
    s = split_detection_map(split, {(1, 0): [det(1, 0.9, A)]})
    assert s.mask_map50 == pytest.approx(1.0) and s.n_gt == 1  # the invisible one is ignored
    s = split_detection_map(split, {(1, 0): []})
    assert s.mask_map50 == 0.0 and s.n_det == 0


def test_a_split_is_scored_on_the_objects_a_detector_was_trained_for(tiny_lmo):
    """GT of objects a detector does not know (train.objects) is not its miss: the true masks of one
    object score 1.0 on that object's GT, and less on every object's."""
    from posekit.datasets import BopDataset
    from posekit.metrics.detection import split_detection_map
    from posekit.types import Detection

    split = BopDataset(tiny_lmo).split("test")
    keys = split.target_keys()
    obj = split.gt(*keys[0])[0].obj_id
    pred = {}
    for k in keys:
        pred[k] = [Detection.from_mask(obj, 1.0, split.mask(*k, g.gt_index, visible=True)) for g in split.gt(*k)
                   if g.obj_id == obj and split.mask(*k, g.gt_index, visible=True).any()]
    assert split_detection_map(split, pred, obj_ids=[obj]).mask_map50 == pytest.approx(1.0)
    assert split_detection_map(split, pred).mask_map50 < 0.5
