"""pybullet placement: objects come to rest on the table and do not sink into each other."""
from __future__ import annotations

import numpy as np
import pytest

from posekit.synth.physics import DropBody, StaticBox, drop_heights, hull_points, settle
from posekit.synth.scene import random_rotation

HALF = np.array([35.0, 22.5, 15.0])  # the tless-like box_a: 70 x 45 x 30 mm


def box_corners(half=HALF) -> np.ndarray:
    return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half


def box_points(half=HALF, n: int = 5) -> np.ndarray:
    """Points on the box's surface (a grid on each face), for penetration checks."""
    s = np.linspace(-1, 1, n)
    g = np.stack(np.meshgrid(s, s), -1).reshape(-1, 2)
    pts = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for sign in (-1, 1):
            p = np.zeros((len(g), 3))
            p[:, axis] = sign
            p[:, others] = g
            pts.append(p)
    return np.concatenate(pts) * half


def start_pose(rng, xy, z) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = [*xy, z]
    return T


def test_drop_heights_by_hand():
    z = drop_heights(np.array([[0.0, 0.0], [0.0, 0.0], [500.0, 0.0]]), np.array([10.0, 10.0, 20.0]), gap=10.0)
    assert z.tolist() == [20.0, 50.0, 30.0]  # r + gap; stacked r1 + r2 + gap above; far away: r + gap


def test_hull_points_keeps_the_corners():
    rng = np.random.default_rng(0)
    pts = np.concatenate([box_corners(), rng.uniform(-0.9, 0.9, (200, 3)) * HALF])
    hull = hull_points(pts)
    assert sorted(map(tuple, hull)) == sorted(map(tuple, box_corners()))
    sphere = rng.standard_normal((500, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)  # every point is a hull vertex
    many = hull_points(sphere, max_points=40)
    assert len(many) == 40
    gaps = np.linalg.norm(sphere[:, None] - many[None], axis=2).min(axis=1)
    assert gaps.max() < 0.6  # farthest-point sampling covers the sphere (unit radius)


def test_boxes_come_to_rest_on_the_table():
    rng = np.random.default_rng(1)
    bodies = [DropBody(box_corners(), start_pose(rng, xy, 80.0))
              for xy in ((0, 0), (300, 0), (0, 300), (300, 300))]
    poses = settle(bodies)
    for T in poses:
        world = box_corners() @ T[:3, :3].T + T[:3, 3]
        assert world[:, 2].min() == pytest.approx(0.0, abs=1.5)  # lowest corner on the table (mm)
        assert np.abs(T[2, :3]).max() > 0.995  # lying on a face, one box axis vertical
    assert all(np.array_equal(a, b) for a, b in zip(poses, settle(bodies)))  # deterministic


def test_heap_in_a_bin_does_not_interpenetrate():
    rng = np.random.default_rng(2)
    n = 8
    xy = rng.uniform(-40, 40, (n, 2))
    z = drop_heights(xy, np.full(n, np.linalg.norm(HALF)), floor=10.0)
    bodies = [DropBody(box_corners(), start_pose(rng, xy[i], z[i])) for i in range(n)]
    walls = [StaticBox((0, 0, 5), (120, 120, 5))]
    walls += [StaticBox((sx * 125, 0, 60), (5, 130, 60)) for sx in (-1, 1)]
    walls += [StaticBox((0, sy * 125, 60), (130, 5, 60)) for sy in (-1, 1)]
    poses = settle(bodies, walls)
    surface = box_points()
    worst = 0.0
    for i in range(n):
        world = surface @ poses[i][:3, :3].T + poses[i][:3, 3]
        assert world[:, 2].min() > 10.0 - 1.5  # above the bin's floor
        assert np.abs(world[:, :2]).max() < 120.0 + 1.5  # inside its walls
        for j in range(n):
            if i != j:
                local = (world - poses[j][:3, 3]) @ poses[j][:3, :3]  # into box j's frame
                depth = (HALF - np.abs(local)).min(axis=1)  # > 0: inside box j, by that much
                worst = max(worst, float(depth.max()))
    assert worst < 3.0  # mm
    heights = np.array([T[2, 3] for T in poses])
    assert heights.max() > 10.0 + 2 * HALF.min()  # a heap: some boxes lie on others
