"""BOP 19 evaluation end to end on tiny rendered datasets, recall worked out by hand."""

import numpy as np
import pytest

from posekit.errors import DatasetError
from posekit.metrics import core_average, evaluate, greedy_match, time_per_image
from posekit.metrics.pose_errors import distance_factor, vsd_errors
from posekit.metrics.recall import RecallCounter
from posekit.metrics.vsd import VsdRenderer, vsd_delta
from posekit.render import render_depth
from posekit.results import ResultRow, write_results
from posekit.testing import box_model
from posekit.types import Pose

from ._data import CAM, build_dataset, rot

BOX1 = box_model(1, (60.0, 40.0, 30.0))
BOX2 = box_model(2, (50.0, 30.0, 20.0))
MESHES = {1: BOX1.mesh, 2: BOX2.mesh}


def P(R, t):
    return Pose(R, np.asarray(t, float))


IMAGES = [
    [(1, P(rot([1, 1, 0], 30), (-80, 0, 600))), (2, P(rot([0, 1, 1], 50), (90, 20, 650)))],
    [(2, P(rot([1, 0, 0], 20), (-100, -60, 620))), (2, P(rot([0, 0, 1], 70), (100, 60, 640))),
     (1, P(rot([0, 1, 0], 40), (0, 80, 700)))],
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_dataset(tmp_path_factory.mktemp("ds") / "tiny", MESHES, IMAGES)


def row(im, obj, score, pose, time):
    return ResultRow(1, im, obj, score, pose.R, pose.t, time)


FAR = P(np.eye(3), (400, 300, 1500))


def test_recall_of_a_hand_made_two_image_results_file(dataset, tmp_path):
    (a1, a2), (b2a, b2b, b1) = ([p for _, p in im] for im in IMAGES)
    rows = [
        row(0, 1, 0.9, a1, 0.5),  # exact: a hit
        row(0, 2, 0.8, FAR, 0.5),  # obj 2 has one instance: only this top estimate counts: a miss
        row(0, 2, 0.3, a2, 0.5),  # exact, but outranked
        row(1, 2, 0.7, b2a, 1.5),  # both instances of obj 2: two hits
        row(1, 2, 0.6, b2b, 1.5),
        row(1, 5, 0.9, b1, 1.5),  # an object that is no target: ignored
        # image 1, obj 1: no estimate: a miss
    ]
    path = tmp_path / "hand_tiny-test.csv"
    write_results(path, rows)
    from posekit.results import read_results

    res = evaluate(dataset, "test", read_results(path), progress=False)
    # 5 targets (1 + 1 in image 0, 2 + 1 in image 1), 3 found under every criterion.
    assert (res.n_targets, res.n_estimates) == (5, 4)
    assert res.ar_vsd == pytest.approx(0.6) and res.ar_mssd == pytest.approx(0.6) and res.ar_mspd == pytest.approx(0.6)
    assert res.ar == pytest.approx(0.6)
    assert res.per_object == pytest.approx({1: 0.5, 2: 2 / 3})
    assert res.time_per_image == pytest.approx(1.0)
    assert set(res.as_dict()) == {"ar", "ar_vsd", "ar_mssd", "ar_mspd", "time_per_image", "n_targets", "n_estimates"}


def test_gt_poses_score_one_and_far_poses_zero(dataset):
    gt_rows = [row(im, o, 1.0, p, 0.1) for im, objs in enumerate(IMAGES) for o, p in objs]
    res = evaluate(dataset, "test", gt_rows, progress=False)
    assert (res.ar, res.ar_vsd, res.ar_mssd, res.ar_mspd) == (1.0, 1.0, 1.0, 1.0)
    far = [row(im, o, 1.0, FAR, -1) for im, objs in enumerate(IMAGES) for o, _ in objs]
    res = evaluate(dataset, "test", far, progress=False)
    assert res.ar == 0.0 and res.time_per_image == -1.0


def test_translation_error_graded_by_mssd_thresholds(dataset):
    # Shift every GT pose along the optical axis by 0.22 diameters: MSSD / diameter = 0.22 is
    # correct for thresholds 0.25 .. 0.50, 6 of 10.
    rows = []
    for im, objs in enumerate(IMAGES):
        for o, p in objs:
            d = {1: BOX1.diameter, 2: BOX2.diameter}[o]
            rows.append(row(im, o, 1.0, P(p.R, p.t + [0, 0, 0.22 * d]), 0.1))
    res = evaluate(dataset, "test", rows, progress=False)
    assert res.ar_mssd == pytest.approx(0.6)


def test_no_results_and_no_targets(dataset, tmp_path):
    res = evaluate(dataset, "test", [], progress=False)
    assert res.ar == 0.0 and res.n_estimates == 0 and res.n_targets == 5
    with pytest.warns(RuntimeWarning, match="no result row"):
        evaluate(dataset, "test", [row(7, 1, 1.0, FAR, 1)], progress=False)
    empty = build_dataset(tmp_path / "empty", MESHES, [[]], targets=False)
    with pytest.raises(DatasetError, match="no targets"):
        evaluate(empty, "test", [], progress=False)


def test_without_targets_file_barely_visible_instances_are_no_targets(tmp_path):
    # Object 2 hides behind object 1 (less than 10 % visible): only object 1 is a target.
    front = P(np.eye(3), (0, 0, 400))
    behind = P(np.eye(3), (0, 0, 450))
    ds = build_dataset(tmp_path / "occ", {1: box_model(1, (80, 80, 20)).mesh, 2: BOX2.mesh},
                       [[(1, front), (2, behind)]], targets=False)
    assert ds.split("test").gt(1, 0)[1].visib_fract < 0.1
    res = evaluate(ds, "test", [row(0, 1, 1.0, front, 1.0), row(0, 2, 1.0, behind, 1.0)], progress=False)
    assert res.n_targets == 1 and res.ar == 1.0 and res.n_estimates == 1


def vsd_full_frame(depth_test, mesh, est, gt, delta, taus):
    """VSD from full-frame renders: the independent route for the windowed renderer."""
    f = distance_factor(CAM)
    return vsd_errors(depth_test * f, render_depth(mesh, est, CAM) * f, render_depth(mesh, gt, CAM) * f, delta, taus)


def test_windowed_vsd_matches_full_frame(dataset):
    split = dataset.split("test")
    frame = split.frame(1, 1)
    models = dataset.models_eval()
    vr = VsdRenderer(models)
    vr.new_image(frame.depth, frame.camera)
    gt = split.gt(1, 1)[0].pose  # partly in front of nothing, object 2
    taus = np.arange(0.05, 0.51, 0.05) * models[2].diameter
    for est in (gt, P(gt.R @ rot([1, 0, 0], 10), gt.t + [4, -3, 6]), P(gt.R, gt.t + [30, 0, 0])):
        got = vr.errors(2, est, ("e", id(est)), gt, ("g", 0), 15.0, taus)
        want = vsd_full_frame(frame.depth, models[2].mesh, est, gt, 15.0, taus)
        np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_array_equal(vr.errors(2, gt, ("gt2",), gt, ("g", 0), 15.0, taus), 0.0)
    np.testing.assert_array_equal(vr.errors(2, FAR, ("far",), gt, ("g", 0), 15.0, taus), 1.0)
    assert vr.renders == 5  # the GT once, each of the 4 estimate keys once; the far one is never rendered


def test_vsd_of_occluded_gt_is_zero(tmp_path):
    # Object 2 half hidden behind a plate: the GT pose still scores VSD 0 (visibility masks).
    plate = box_model(3, (60, 120, 5)).mesh
    occluded = P(np.eye(3), (25, 0, 600))
    ds = build_dataset(tmp_path / "half", {2: BOX2.mesh, 3: plate}, [[(2, occluded), (3, P(np.eye(3), (0, 0, 500)))]])
    frame = ds.split("test").frame(1, 0)
    vr = VsdRenderer(ds.models_eval())
    vr.new_image(frame.depth, frame.camera)
    taus = np.array([5.0, 20.0])
    np.testing.assert_array_equal(vr.errors(2, occluded, ("e",), occluded, ("g",), 15.0, taus), 0.0)
    # Moved 20 mm right, into the hidden part, then no longer matches the visible surface.
    moved = vr.errors(2, P(np.eye(3), (45, 0, 600)), ("m",), occluded, ("g",), 15.0, taus)
    assert (moved > 0.2).all()


def test_greedy_match_by_hand():
    # Two estimates (ranked), two GT. Estimate 0 is closest to GT 1 (0.1) and takes it; estimate 1
    # then gets GT 0 only where its error 0.3 is below the threshold.
    errors = np.array([[[0.2], [0.1]], [[0.3], [0.05]]]).repeat(2, axis=2)  # (E=2, G=2, C=2)
    m = greedy_match(errors, np.array([0.25, 0.5]), np.array([True, True]))
    np.testing.assert_array_equal(m, [[False, True], [True, True]])
    # GT 1 not valid (not a target): estimate 0 takes GT 0 instead, estimate 1 finds nothing.
    m = greedy_match(errors, np.array([0.25, 0.5]), np.array([True, False]))
    np.testing.assert_array_equal(m, [[True, True], [False, False]])
    # Ties go to the lower GT index; an error equal to the threshold does not match.
    m = greedy_match(np.array([[[0.1], [0.1]]]), np.array([0.1000001]), np.array([True, True]))
    np.testing.assert_array_equal(m[:, 0], [True, False])
    assert not greedy_match(np.array([[[0.1]]]), np.array([0.1]), np.array([True])).any()


def test_recall_counter_per_object():
    c = RecallCounter()
    hit = {"vsd": np.zeros((1, 1, 10)), "mssd": np.zeros((1, 1, 1)), "mspd": np.zeros((1, 1, 1))}
    miss = {k: v + 100.0 for k, v in hit.items()}
    c.add(1, hit, np.array([True]))
    c.add(1, miss, np.array([True]))
    c.add(2, hit, np.array([True]))
    assert c.n_targets == 3
    assert c.average_recalls() == pytest.approx({"vsd": 2 / 3, "mssd": 2 / 3, "mspd": 2 / 3})
    assert c.average_recalls(1)["mssd"] == pytest.approx(0.5)


def test_times_and_core_average():
    R, t = np.eye(3), np.zeros(3)
    assert time_per_image([ResultRow(1, 0, 1, 1, R, t, 0.5), ResultRow(1, 0, 2, 1, R, t, 0.5),
                           ResultRow(1, 1, 1, 1, R, t, 1.0)]) == pytest.approx(0.75)
    assert time_per_image([ResultRow(1, 0, 1, 1, R, t, -1)]) == -1.0
    from posekit.metrics import EvalResult

    a = EvalResult(0.6, 0.5, 0.6, 0.7, 1.0, 10, 12)
    b = EvalResult(0.4, 0.3, 0.4, 0.5, 3.0, 5, 5)
    avg = core_average({"lmo": a, "tudl": b})
    assert (avg.ar, avg.ar_vsd, avg.time_per_image, avg.n_targets) == pytest.approx((0.5, 0.4, 2.0, 15))
    assert core_average({"a": a, "b": EvalResult(0, 0, 0, 0, -1.0, 1, 1)}).time_per_image == -1.0


def test_itodd_delta():
    assert vsd_delta("itodd") == 5.0 and vsd_delta("lmo") == 15.0
