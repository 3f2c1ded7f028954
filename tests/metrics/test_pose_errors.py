"""Pose errors against values worked out by hand and against a plain per-pair loop."""
import math

import numpy as np
import pytest

from posekit.datasets import symmetry_transforms
from posekit.metrics.pose_errors import (
    distance_factor,
    mspd_matrix,
    mssd_matrix,
    spheres_overlap,
    vsd_errors,
)
from posekit.testing import box_model
from posekit.types import CameraIntrinsics, Pose

from ._data import rot

CAM = CameraIntrinsics(572.4, 573.6, 325.3, 242.0, 640, 480)
BOX = box_model(1, (60.0, 40.0, 30.0))
V = BOX.mesh.vertices.astype(np.float64)
EYE = np.eye(4)[None]


def pose(R=None, t=(10.0, -20.0, 500.0)):
    return Pose(np.eye(3) if R is None else R, np.asarray(t, float))


def errs(est, gt, syms=EYE, vertices=V):
    args = (est.R[None], est.t[None], gt.R[None], gt.t[None], vertices, syms)
    return float(mssd_matrix(*args)[0, 0]), float(mspd_matrix(*args, CAM)[0, 0])


def test_gt_pose_scores_zero():
    gt = pose(rot([0.3, 1, -0.2], 40))
    assert errs(gt, gt) == (0.0, 0.0)


@pytest.mark.parametrize("shift", [(3.0, 4.0, 0.0), (0.0, 0.0, 7.5), (-1.0, 2.0, -2.0)])
def test_pure_translation_gives_mssd_equal_to_its_length(shift):
    gt = pose(rot([1, 0, 0], 25))
    est = Pose(gt.R, gt.t + np.array(shift))
    mssd, _ = errs(est, gt)
    assert mssd == pytest.approx(np.linalg.norm(shift), abs=1e-9)


def test_discrete_symmetry_gives_zero():
    # A box is symmetric under 180 degrees about each axis; the GT times that symmetry scores 0.
    flip = np.eye(4)
    flip[:3, :3] = rot([0, 0, 1], 180)
    syms = symmetry_transforms({"symmetries_discrete": [flip.ravel().tolist()]})
    gt = pose(rot([0.2, 0.5, 1], 30))
    sym_pose = Pose(gt.R @ flip[:3, :3], gt.t)
    mssd, mspd = errs(sym_pose, gt, syms)
    assert mssd == pytest.approx(0.0, abs=1e-9) and mspd == pytest.approx(0.0, abs=1e-9)
    # Without the symmetry, the same pose is off by the box's full xy diagonal (72.1 mm).
    mssd_nosym, _ = errs(sym_pose, gt)
    assert mssd_nosym == pytest.approx(2 * math.hypot(30, 20), abs=1e-9)


def test_symmetry_with_offset_axis():
    # Object whose symmetry axis is the line x = 50, y = 0 (a transform with translation).
    S = np.eye(4)
    S[:3, :3] = rot([0, 0, 1], 180)
    S[:3, 3] = [100.0, 0.0, 0.0]
    syms = symmetry_transforms({"symmetries_discrete": [S.ravel().tolist()]})
    verts = V + np.array([50.0, 0.0, 0.0])
    gt = pose(rot([1, 1, 0], 20))
    est = Pose(gt.R @ S[:3, :3], gt.R @ S[:3, 3] + gt.t)
    mssd, mspd = errs(est, gt, syms, verts)
    assert mssd == pytest.approx(0.0, abs=1e-6) and mspd == pytest.approx(0.0, abs=1e-6)


def test_mspd_of_a_known_pixel_shift():
    # Shifting the pose 5 mm along x moves each vertex u by fx * 5 / z; the largest shift is at
    # the nearest vertices, z = 500 - 15 mm.
    gt = pose(t=(0.0, 0.0, 500.0))
    est = pose(t=(5.0, 0.0, 500.0))
    _, mspd = errs(est, gt)
    assert mspd == pytest.approx(CAM.fx * 5.0 / 485.0, rel=1e-12)


def test_rotation_mssd_by_hand():
    # 90 degrees about z moves corner (x, y, z) to (-y, x, z): distance |(x + y, y - x)| = sqrt(2) |(x, y)|,
    # the same for every corner of the box: sqrt(2) * |(30, 20)|.
    gt = pose()
    est = pose(rot([0, 0, 1], 90))
    mssd, _ = errs(est, gt)
    assert mssd == pytest.approx(math.sqrt(2) * math.hypot(30, 20), abs=1e-9)


def brute_force(R_e, t_e, R_g, t_g, pts, syms, cam):
    """bop_toolkit's definition, one pair and one symmetry at a time."""
    mssd = np.zeros((len(R_e), len(R_g)))
    mspd = np.zeros_like(mssd)
    for e in range(len(R_e)):
        pe = pts @ R_e[e].T + t_e[e]
        for g in range(len(R_g)):
            ds, dp = [], []
            for S in syms:
                Rs, ts = R_g[g] @ S[:3, :3], R_g[g] @ S[:3, 3] + t_g[g]
                pg = pts @ Rs.T + ts
                ds.append(np.linalg.norm(pe - pg, axis=1).max())
                dp.append(np.linalg.norm(cam.project(pe) - cam.project(pg), axis=1).max())
            mssd[e, g], mspd[e, g] = min(ds), min(dp)
    return mssd, mspd


def test_matrices_equal_a_plain_loop():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * 30
    syms = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, step=0.3)
    R_e = np.stack([rot(rng.normal(size=3), d) for d in (5, 40, 170)])
    t_e = rng.normal(size=(3, 3)) * 20 + [0, 0, 600]
    R_g = np.stack([rot(rng.normal(size=3), d) for d in (10, 80)])
    t_g = rng.normal(size=(2, 3)) * 20 + [0, 0, 600]
    want_s, want_p = brute_force(R_e, t_e, R_g, t_g, pts, syms, CAM)
    np.testing.assert_allclose(mssd_matrix(R_e, t_e, R_g, t_g, pts, syms), want_s, rtol=1e-9)
    np.testing.assert_allclose(mspd_matrix(R_e, t_e, R_g, t_g, pts, syms, CAM), want_p, rtol=1e-9)


def test_chunking_does_not_change_results(monkeypatch):
    import posekit.metrics.pose_errors as pe

    rng = np.random.default_rng(4)
    pts = rng.normal(size=(50, 3)) * 30
    syms = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 1, 0], "offset": [0, 0, 0]}]}, step=0.5)
    R = np.stack([rot(rng.normal(size=3), d) for d in (5, 60)])
    t = np.array([[0, 0, 500.0], [10, 5, 520]])
    full = mssd_matrix(R, t, R[::-1], t[::-1], pts, syms), mspd_matrix(R, t, R[::-1], t[::-1], pts, syms, CAM)
    monkeypatch.setattr(pe, "CHUNK_ELEMENTS", 60)
    chunked = mssd_matrix(R, t, R[::-1], t[::-1], pts, syms), mspd_matrix(R, t, R[::-1], t[::-1], pts, syms, CAM)
    np.testing.assert_allclose(chunked[0], full[0], rtol=1e-12)
    np.testing.assert_allclose(chunked[1], full[1], rtol=1e-12)


def test_empty_inputs():
    assert mssd_matrix(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.eye(3)[None], np.zeros((1, 3)), V, EYE).shape == (0, 1)


TAUS = np.array([5.0, 10.0, 20.0])


def test_vsd_by_hand():
    # 1x6 crop. GT visible on px 0-3, est on px 2-5; on the overlap (2, 3) the distances differ by 8 and 12 mm.
    test = np.array([[500, 500, 500, 500, 500, 500.0]])
    d_gt = np.array([[500, 500, 500, 500, 0, 0.0]])
    d_est = np.array([[0, 0, 508, 488, 500, 500.0]])
    # est px 2 is 8 mm behind the test surface, within delta = 15: visible. Union 6, intersection 2.
    e = vsd_errors(test, d_est, d_gt, 15.0, TAUS)
    # tau 5: both overlap px cost 1 -> (2 + 4) / 6; tau 10: only the 12 mm one -> (1 + 4) / 6; tau 20: 4 / 6.
    np.testing.assert_allclose(e, [6 / 6, 5 / 6, 4 / 6])


def test_vsd_visibility_bop19():
    # est px 2 is 20 mm behind the test surface (occluded, delta 15) but GT is visible there, so it
    # stays in the est mask (bop19 rule); px 3 has no test depth, so it counts as visible.
    test = np.array([[500, 500, 500, 0.0]])
    d_gt = np.array([[500, 500, 500, 0.0]])
    d_est = np.array([[0, 0, 520, 700.0]])
    e = vsd_errors(test, d_est, d_gt, 15.0, TAUS)
    # union = {0, 1, 2, 3}, inter = {2} with |500 - 520| = 20 >= every tau: (1 + 3) / 4 = 1.
    np.testing.assert_allclose(e, [1.0, 1.0, 1.0])
    e2 = vsd_errors(test, d_est, d_gt, 15.0, np.array([25.0]))
    np.testing.assert_allclose(e2, [3 / 4])


def test_vsd_identical_is_zero_and_nothing_visible_is_one():
    test = np.full((3, 3), 400.0)
    d = np.zeros((3, 3))
    d[1, 1] = 400.0
    np.testing.assert_array_equal(vsd_errors(test, d, d, 15.0, TAUS), [0, 0, 0])
    np.testing.assert_array_equal(vsd_errors(test, np.zeros((3, 3)), np.zeros((3, 3)), 15.0, TAUS), [1, 1, 1])
    # A GT fully hidden behind the test surface (40 mm in front of it), est likewise: union empty -> 1.
    hidden = np.where(d > 0, 440.0, 0.0)
    np.testing.assert_array_equal(vsd_errors(test, hidden, hidden, 15.0, TAUS), [1, 1, 1])


def test_distance_factor():
    cam = CameraIntrinsics(100.0, 200.0, 1.0, 2.0, 4, 5)
    f = distance_factor(cam)
    assert f.shape == (5, 4)
    assert f[2, 1] == 1.0
    assert f[4, 3] == pytest.approx(math.sqrt((2 / 100) ** 2 + (2 / 200) ** 2 + 1))
    np.testing.assert_array_equal(distance_factor(cam, (1, 2, 3, 5)), f[2:5, 1:3])


def test_spheres_overlap():
    assert spheres_overlap(50.0, np.array([0, 0, 500.0]), np.array([60.0, 0, 500.0]))
    assert not spheres_overlap(50.0, np.array([0, 0, 500.0]), np.array([300.0, 0, 500.0]))
    assert not spheres_overlap(50.0, np.array([0, 0, -500.0]), np.array([0, 0, 500.0]))


def test_cap_keeps_small_errors_exact_and_large_ones_large():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(400, 3)) * 30
    syms = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, step=0.05)
    R_g = np.stack([rot(rng.normal(size=3), 30)])
    t_g = np.array([[0, 0, 600.0]])
    R_e = np.stack([R_g[0] @ rot([0, 0, 1], 33) @ rot([1, 0, 0], a) for a in (1, 3, 60)])
    t_e = t_g + [[1, 0, 0], [0, 2, 0], [90, 0, 0]]
    for fn, extra, cap in ((mssd_matrix, (), 20.0), (mspd_matrix, (CAM,), 20.0)):
        exact = fn(R_e, t_e, R_g, t_g, pts, syms, *extra)
        capped = fn(R_e, t_e, R_g, t_g, pts, syms, *extra, cap=cap)
        small = exact < cap
        assert small.sum() == 2 and not small[2, 0]
        np.testing.assert_allclose(capped[small], exact[small], rtol=1e-12)
        assert (capped[~small] >= cap).all()
        want = brute_force(R_e, t_e, R_g, t_g, pts, syms, CAM)[0 if fn is mssd_matrix else 1]
        np.testing.assert_allclose(exact, want, rtol=1e-9)
