"""Candidate symmetric poses: representatives, classes modulo texture-aware symmetries, the reprojection check."""
from __future__ import annotations

import numpy as np

from posekit.datasets.symmetry import symmetry_transforms
from posekit.plugins.verifiers.features import ratio_matches
from posekit.plugins.verifiers.symmetry_search import (
    CandidateSet,
    consistent_counts,
    distinct_modulo,
    transform_distance,
    transfer,
)

from .scenes import CAN_SPEC, CAMERA, about_z, base_pose

D2 = np.stack([np.eye(4), np.diag([-1.0, -1.0, 1.0, 1.0]), np.diag([-1.0, 1.0, -1.0, 1.0]),
               np.diag([1.0, -1.0, -1.0, 1.0])])


def test_transform_distance_of_a_rotation_about_z():
    # a point at radius r moves by 2 r sin(theta / 2) when turned by theta
    d = transform_distance(about_z(60.0)[None], np.eye(4)[None], 50.0)
    np.testing.assert_allclose(d, [[2 * 50.0 * np.sin(np.radians(30.0))]], rtol=1e-9)


def test_candidate_set_cells():
    T = symmetry_transforms(CAN_SPEC, np.radians(2.5))  # 144
    cands = CandidateSet.build(T, 24, 50.0)
    assert len(cands.reps) == 24 and cands.reps[0] == 0
    d = transform_distance(cands.transforms, cands.transforms[cands.reps], 50.0)
    np.testing.assert_allclose(d[np.arange(len(T)), cands.cell], d.min(axis=1))  # each in its nearest cell
    assert sum(len(cands.members(r)) for r in range(24)) == 144
    assert cands.spacing == d.min(axis=1).max()
    # a mirror image is no pose
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])[None]
    assert len(CandidateSet.build(np.concatenate([T[:2], mirror]), 8, 50.0).transforms) == 2


def test_distinct_modulo_the_texture_aware_symmetries():
    # a box whose label keeps only the half-turn about z: the flips about x and y are one class
    keep = distinct_modulo(D2, D2[:2], 50.0, 0.5)
    np.testing.assert_array_equal(keep, [0, 2])
    np.testing.assert_array_equal(distinct_modulo(D2, np.eye(4)[None], 50.0, 0.5), [0, 1, 2, 3])
    np.testing.assert_array_equal(distinct_modulo(D2, D2, 50.0, 0.5), [0])


def test_consistent_counts_prefer_the_true_symmetry():
    pose = base_pose(500.0).matrix
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30.0, 30.0, (20, 3))
    cands = np.stack([np.eye(4), about_z(90.0), about_z(91.0), about_z(180.0)])
    cam = (pose @ cands[1])[:3, :3] @ pts.T + (pose @ cands[1])[:3, 3:4]
    scene = (CAMERA.K @ cam).T
    scene = scene[:, :2] / scene[:, 2:]
    hard, soft = consistent_counts(pose, cands, pts, scene, np.arange(20), CAMERA.K, 3.0)
    assert hard[1] == 20 and np.isclose(soft[1], 20.0)
    assert soft[1] > soft[2] > max(soft[0], soft[3])  # 1 degree off: smaller weights
    # the same scene keypoint matched twice counts once
    hard2, _ = consistent_counts(pose, cands[1:2], np.concatenate([pts, pts]), np.concatenate([scene, scene]),
                                 np.tile(np.arange(20), 2), CAMERA.K, 3.0)
    assert hard2[0] == 20


def test_transfer_maps_a_scene_point_into_the_render_of_another_symmetry():
    pose = base_pose(500.0).matrix
    X = np.array([[30.0, 0.0, 10.0]])  # a model point
    cam_point = (pose @ about_z(40.0))[:3, :3] @ X[0] + (pose @ about_z(40.0))[:3, 3]  # seen under S = Rz(40)
    pix = transfer(pose, about_z(40.0)[None], about_z(10.0), cam_point[None], CAMERA.K)
    seen = (pose @ about_z(10.0))[:3, :3] @ X[0] + (pose @ about_z(10.0))[:3, 3]  # where the render shows X
    expected = (CAMERA.K @ seen)[:2] / seen[2]
    np.testing.assert_allclose(pix[0, 0], expected, atol=1e-6)


def test_ratio_matches_by_hand():
    d = np.array([[1.0, 5.0, 6.0],  # clear nearest: 1 / 5 < 0.8
                  [4.0, 4.5, 9.0],  # ambiguous: 4 / 4.5 > 0.8
                  [7.0, 7.0, 0.5]])  # clear: train 2
    q, t = ratio_matches(d, 0.8)
    assert sorted(zip(q.tolist(), t.tolist())) == [(0, 0), (2, 2)]
