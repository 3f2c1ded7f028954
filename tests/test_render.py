"""Rendering checked by independent routes: analytic box geometry and back-projection."""
import math

import numpy as np
import pytest

from posekit.render import Light, Renderer, projected_window, render_depth
from posekit.testing import box_model, box_scene_frame
from posekit.types import CameraIntrinsics, Mesh, Pose

CAM = CameraIntrinsics(572.4, 573.6, 325.3, 242.0, 640, 480)
SIZE = np.array([60.0, 40.0, 30.0])


def rot(axis, deg):
    from posekit.datasets import rotation_about_axis

    return rotation_about_axis(math.radians(deg), axis)[0]


def box_surface_distance(p, half):
    """Distance of points on or near an axis-aligned box's surface (0 on the surface)."""
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    return np.abs(outside + inside)


@pytest.mark.parametrize("R", [np.eye(3), rot([1, 1, 0], 35), rot([0.2, -1, 0.4], 120)])
def test_backprojected_depth_lies_on_the_posed_model(R):
    pose = Pose(R, np.array([15.0, -10.0, 420.0]))
    out = Renderer({1: box_model(1, tuple(SIZE)).mesh}).render(CAM, [(1, pose)], colour=False)
    pts = CAM.backproject(out.depth)[out.instance == 0].astype(np.float64)
    assert len(pts) > 1000
    local = pose.inverse().apply(pts)
    assert box_surface_distance(local, SIZE / 2).max() < 0.5  # sub-millimetre


def test_analytic_front_face_depth_and_mask():
    frame, mask = box_scene_frame(camera=CAM)
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
    out = Renderer({1: box_model(1).mesh}).render(CAM, [(1, pose)], colour=False)
    hit = out.instance == 0
    # Same silhouette as the analytic frame, up to pixels on the boundary.
    assert (hit ^ mask).sum() <= 0.02 * mask.sum()
    assert np.allclose(out.depth[hit], 485.0, atol=1e-3)
    assert (out.depth[~hit] == 0).all()
    # Normals of the front face point at the camera (-z).
    assert np.allclose(out.normals[hit], [0, 0, -1], atol=1e-5)


def test_occlusion_and_instance_ids():
    near = Pose(np.eye(3), np.array([0.0, 0.0, 400.0]))
    far = Pose(np.eye(3), np.array([20.0, 0.0, 600.0]))
    r = Renderer({1: box_model(1).mesh, 2: box_model(2, (200.0, 200.0, 10.0)).mesh})
    out = r.render(CAM, [(2, far), (1, near)], colour=False)
    front = out.instance == 1
    back = out.instance == 0
    assert front.sum() > 0 and back.sum() > 0
    assert np.allclose(out.depth[front], 385.0, atol=1e-3)
    assert np.allclose(out.depth[back], 595.0, atol=1e-3)
    # The near box hides part of the far plate: the plate's visible area is smaller alone.
    alone = r.render(CAM, [(2, far)], colour=False).instance == 0
    assert alone.sum() == back.sum() + (front & alone).sum()


def test_vertex_colour_and_lambert_shading():
    v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    colors = np.full((4, 3), 200, np.uint8)
    mesh = Mesh(v, f, vertex_colors=colors)
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 300.0]))
    out = Renderer({0: mesh}).render(CAM, [(0, pose)], lights=[Light((0, 0, 1), 0.5)], ambient=0.5)
    # Light straight along +z hits the plane (normal -z) head on: 200 * (0.5 + 0.5) = 200.
    assert tuple(out.rgb[242, 325]) == (200, 200, 200)
    side = Renderer({0: mesh}).render(CAM, [(0, pose)], lights=[Light((1, 0, 0), 0.5)], ambient=0.5)
    assert tuple(side.rgb[242, 325]) == (100, 100, 100)


def test_texture_lookup_through_uvs():
    v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    tex = np.zeros((2, 2, 3), np.uint8)
    tex[:, 0] = (255, 0, 0)  # left half red (u < 0.5)
    tex[:, 1] = (0, 0, 255)  # right half blue
    mesh = Mesh(v, f, uv=uv, texture=tex)
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 300.0]))
    out = Renderer({0: mesh}).render(CAM, [(0, pose)], lights=[], ambient=1.0)
    assert tuple(out.rgb[242, 325 - 60]) == (255, 0, 0)
    assert tuple(out.rgb[242, 325 + 60]) == (0, 0, 255)


def test_roi_matches_full_render():
    pose = Pose(rot([0, 1, 0], 30), np.array([0.0, 0.0, 450.0]))
    mesh = box_model(1).mesh
    full = render_depth(mesh, pose, CAM)
    part = render_depth(mesh, pose, CAM, roi=(200, 150, 450, 350))
    assert np.array_equal(full[150:350, 200:450], part[150:350, 200:450])
    assert (part[:150] == 0).all()


def test_model_raycaster_matches_renderer():
    from posekit.render import ModelRaycaster

    mesh = box_model(1).mesh
    pose = Pose(rot([0.3, 1, 0.2], 50), np.array([12.0, -8.0, 450.0]))
    full = render_depth(mesh, pose, CAM)
    rc = ModelRaycaster({1: mesh})
    win = projected_window(mesh.vertices, pose, CAM)
    x0, y0, x1, y1 = win
    crop = rc.depth(1, pose, CAM, win)
    assert np.abs(crop - full[y0:y1, x0:x1]).max() < 1e-3
    assert (full[:y0] == 0).all() and (full[y1:] == 0).all()  # nothing outside the window
    assert np.abs(rc.depth(1, pose, CAM) - full).max() < 1e-3


def test_projected_window_bounds_the_render():
    mesh = box_model(1).mesh
    pose = Pose(rot([1, 2, 3], 40), np.array([30.0, -20.0, 450.0]))
    depth = render_depth(mesh, pose, CAM)
    x0, y0, x1, y1 = projected_window(mesh.vertices, pose, CAM)
    ys, xs = np.nonzero(depth)
    assert x0 <= xs.min() and xs.max() < x1 and y0 <= ys.min() and ys.max() < y1
    assert (x1 - x0) <= np.ptp(xs) + 3 and (y1 - y0) <= np.ptp(ys) + 3  # tight
    assert projected_window(mesh.vertices, Pose(np.eye(3), np.array([0.0, 0.0, -500.0])), CAM) is None
    assert projected_window(mesh.vertices, Pose(np.eye(3), np.array([5000.0, 0.0, 500.0])), CAM) is None
