"""PPF estimators on rendered scenes with known poses."""
import numpy as np
import pytest

from posekit.datasets import symmetry_transforms
from posekit.plugins.pose.ppf.estimator import PPFFull, PPFMasked
from posekit.testing import PoseEstimatorContract
from posekit.types import Detection, Pose
from tests.plugins.pose.conftest import (
    CAM,
    DRILL_POSES,
    cylinder_mesh,
    object_model,
    plate,
    render_scene,
    rot,
    table_scene,
    ycb_mesh,
)


def mssd(est: Pose, gt: Pose, vertices, syms) -> float:
    """Maximum symmetric surface distance, by brute force (independent of posekit.metrics)."""
    v = vertices.astype(np.float64)
    pe = est.apply(v)
    best = np.inf
    for S in syms:
        pg = gt.apply(v @ S[:3, :3].T + S[:3, 3])
        best = min(best, np.linalg.norm(pe - pg, axis=1).max())
    return best


@pytest.mark.parametrize("kernels", ["auto", "torch"])
@pytest.mark.parametrize("pose", DRILL_POSES)
def test_masked_recovers_known_pose_noise_free(pose, kernels):
    mesh = ycb_mesh()
    model = object_model(1, mesh)
    frame, inst = table_scene(mesh, pose, model.diameter)
    det = Detection.from_mask(1, 1.0, inst == 0)
    (hyp,) = PPFMasked(kernels=kernels).estimate(frame, [det], {1: model})
    assert hyp.detection is det
    assert hyp.pose.rotation_error_deg(pose) < 2.0
    assert hyp.pose.translation_error(pose) < 2.0
    assert hyp.score > 0.3


@pytest.mark.parametrize("kernels", ["auto", "torch"])
def test_full_scene_finds_the_object_among_clutter(kernels):
    mesh, pose = ycb_mesh(), DRILL_POSES[0]
    model = object_model(1, mesh)
    box = (plate(120.0, 60.0), Pose(rot([1, 1, 0], 25), np.array([150.0, 80.0, 700.0])))
    frame, _ = table_scene(mesh, pose, model.diameter, extra=[box])
    hyps = PPFFull(ref_stride=8, kernels=kernels).estimate(frame, None, {1: model})
    assert 1 <= len(hyps) <= 5
    best = max(hyps, key=lambda h: h.score)
    assert best.pose.rotation_error_deg(pose) < 2.0 and best.pose.translation_error(pose) < 2.0


def test_noise_and_half_occlusion_within_bop_mssd():
    mesh, pose = ycb_mesh(), DRILL_POSES[0]
    model = object_model(1, mesh)
    alone, inst_alone = table_scene(mesh, pose, model.diameter)
    full_area = (inst_alone == 0).sum()
    # An occluding panel in front of the left half of the object.
    ys, xs = np.nonzero(inst_alone == 0)
    u_mid = np.median(xs)
    z = pose.t[2] - 0.6 * model.diameter
    x_mid = (u_mid - CAM.cx) / CAM.fx * z
    panel = (plate(400.0, 4.0), Pose(np.eye(3), np.array([x_mid - 200.0, 0.0, z])))
    frame, inst = table_scene(mesh, pose, model.diameter, extra=[panel], noise=3.0, seed=1)
    visible = inst == 0
    assert 0.35 < visible.sum() / full_area < 0.65
    (hyp,) = PPFMasked().estimate(frame, [Detection.from_mask(1, 1.0, visible)], {1: model})
    assert mssd(hyp.pose, pose, mesh.vertices, model.symmetries) < 0.1 * model.diameter


def test_symmetric_object_recovered_up_to_its_symmetry():
    mesh = cylinder_mesh()
    syms = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
                                "symmetries_discrete": [np.diag([1.0, -1, -1, 1]).ravel().tolist()]}, np.radians(2.5))
    model = object_model(1, mesh, symmetries=syms, geometric=syms)
    pose = Pose(rot([1, 0.5, 0], 60), np.array([10.0, 5.0, 600.0]))
    frame, inst = table_scene(mesh, pose, model.diameter)
    (hyp,) = PPFMasked().estimate(frame, [Detection.from_mask(1, 1.0, inst == 0)], {1: model})
    assert mssd(hyp.pose, pose, mesh.vertices, syms) < 0.03 * model.diameter
    # The symmetry axis (model z) must match even though the angle about it is arbitrary.
    axis_err = np.degrees(np.arccos(min(1.0, abs(hyp.pose.R[:, 2] @ pose.R[:, 2]))))
    assert axis_err < 2.0


def test_no_hypothesis_without_evidence():
    mesh, pose = ycb_mesh(), DRILL_POSES[0]
    model = object_model(1, mesh)
    frame, inst = table_scene(mesh, pose, model.diameter)
    est = PPFMasked()
    empty = Detection.from_mask(1, 1.0, np.zeros_like(inst, dtype=bool))
    assert est.estimate(frame, [empty], {1: model}) == []
    # A mask over pixels with no depth at all.
    no_depth = frame.depth == 0
    no_depth[:, :] = False
    no_depth[:20, :20] = True
    blank = type(frame)(0, 0, CAM, frame.rgb, np.where(no_depth, 0, frame.depth).astype(np.float32))
    assert est.estimate(blank, [Detection.from_mask(1, 1.0, no_depth)], {1: model}) == []
    # The object is absent: only the table and a box. Whatever depth-only voting
    # fits into the planes must score well below a real find (about 0.8 here).
    table = Pose(np.eye(3), np.array([0.0, 0.0, 800.0]))
    box = (plate(90.0, 50.0), Pose(rot([1, 0, 0], 30), np.array([0.0, 0.0, 700.0])))
    scene, _ = render_scene([(plate(), table), box])
    hyps = PPFFull(ref_stride=8).estimate(scene, None, {1: model})
    assert all(h.score < 0.5 for h in hyps)
    present, _ = table_scene(mesh, pose, model.diameter)
    found = PPFFull(ref_stride=8).estimate(present, None, {1: model})
    assert max(h.score for h in found) > 0.7


class TestMaskedContract(PoseEstimatorContract):
    @pytest.fixture
    def estimator(self):
        return PPFMasked()


class TestFullContract(PoseEstimatorContract):
    @pytest.fixture
    def estimator(self):
        return PPFFull(ref_stride=10)


def test_score_bound_skips_only_detections_that_cannot_reach_the_top():
    """With the instance counts known, a detection scoring below its object's inst_count-th best hypothesis
    gets no search (a hypothesis scores at most its detection's score); the best hypotheses stay the same."""
    import dataclasses

    mesh, pose = ycb_mesh(), DRILL_POSES[0]
    model = object_model(1, mesh)
    frame, inst = table_scene(mesh, pose, model.diameter)
    frame = dataclasses.replace(frame, instances={1: 1})
    true = Detection.from_mask(1, 0.9, inst == 0)
    decoys = []
    for (x, y), score in [((20, 20), 0.6), ((540, 20), 0.05 + 1e-3), ((20, 380), 0.2)]:
        m = np.zeros_like(inst, dtype=bool)
        m[y:y + 80, x:x + 80] = True  # patches of the table in three corners
        decoys.append(Detection.from_mask(1, score, m & (inst == 1)))

    def searched(**params):
        est = PPFMasked(**params)
        seen = []
        real = est._search_detection
        est._search_detection = lambda fr, d, det, m, clock: (seen.append(det.score), real(fr, d, det, m, clock))[1]
        return est.estimate(frame, [decoys[1], true, decoys[0], decoys[2]], {1: model}), seen

    everything, seen_all = searched(score_bound=False)
    bounded, seen_bound = searched()
    assert sorted(seen_all, reverse=True) == [0.9, 0.6, 0.2, 0.05 + 1e-3]
    best = max(bounded, key=lambda h: h.score)
    assert best.detection is true and best.pose.rotation_error_deg(pose) < 2.0
    # Round 0 searches the best detection of the object (its inst_count is 1); the rest only where their
    # score reaches that hypothesis's.
    first = max(h.score for h in bounded if h.detection is true)
    assert seen_bound == [0.9] + [s for s in (0.6, 0.2, 0.05 + 1e-3) if s >= first]
    assert len(seen_bound) < 4
    top = max(everything, key=lambda h: h.score)
    assert top.detection is true and np.allclose(top.pose.matrix, best.pose.matrix, atol=1e-6)
    # Without instance counts nothing is skipped.
    frame = dataclasses.replace(frame, instances=None)
    assert len(searched()[1]) == 4


def test_score_bound_rounds_take_inst_count_per_object_while_it_can_still_matter():
    from posekit.types import PoseHypothesis

    dets = [Detection.from_mask(o, s, np.ones((4, 4), bool)) for o, s in
            [(1, 0.9), (2, 0.8), (1, 0.7), (1, 0.6), (2, 0.5), (1, 0.4), (3, 0.3), (1, 0.2)]]
    tasks = [(None, None, d, None) for d in dets]
    counts = {1: 1, 2: 2}  # object 3: no count, searched at once
    now, later = PPFMasked._next_round(list(range(8)), tasks, [], counts)
    assert now == [0, 1, 4, 6] and later == [2, 3, 5, 7]
    # Object 1 has a hypothesis at 0.5: its detections below 0.5 cannot matter; of the others the next
    # round takes the best (inst_count 1), the rest wait for the floor that one sets.
    hyps = [PoseHypothesis(1, Pose(np.eye(3), np.zeros(3)), 0.5, dets[0])]
    now, later = PPFMasked._next_round(later, tasks, hyps, counts)
    assert now == [2] and later == [3]
    # Detection 2 (0.7) gave a hypothesis at 0.65: detection 3 (0.6) can no longer reach the top.
    hyps.append(PoseHypothesis(1, Pose(np.eye(3), np.zeros(3)), 0.65, dets[2]))
    assert PPFMasked._next_round(later, tasks, hyps, counts) == ([], [])
    # ... had it found one at 0.55 only, detection 3 would still be searched.
    hyps[-1] = PoseHypothesis(1, Pose(np.eye(3), np.zeros(3)), 0.55, dets[2])
    assert PPFMasked._next_round(later, tasks, hyps, counts) == ([3], [])
    # Object 2 (two instances) has one hypothesis only: no floor yet, all of its detections go on.
    hyps.append(PoseHypothesis(2, Pose(np.eye(3), np.zeros(3)), 0.7, dets[1]))
    assert PPFMasked._next_round([4], tasks, hyps, counts) == ([4], [])
