"""posekit.viz on small arrays, pixels checked by hand."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from posekit import viz
from posekit.testing import box_model, box_scene_frame
from posekit.types import CameraIntrinsics, Pose


def turbo(level: int) -> tuple[int, int, int]:
    bgr = cv2.applyColorMap(np.array([[level]], np.uint8), cv2.COLORMAP_TURBO)[0, 0]
    return tuple(int(c) for c in bgr[::-1])


def test_depth_colormap_range_and_missing_pixels():
    depth = np.array([[0.0, 500.0, 1000.0], [750.0, 0.0, 2000.0]], np.float32)
    out = viz.depth_colormap(depth, lo=500.0, hi=1000.0)
    assert out.shape == (2, 3, 3) and out.dtype == np.uint8
    assert tuple(out[0, 0]) == (0, 0, 0) and tuple(out[1, 1]) == (0, 0, 0)  # missing depth is black
    assert tuple(out[0, 1]) == turbo(0) and tuple(out[0, 2]) == turbo(255)
    assert tuple(out[1, 0]) == turbo(128)  # (750 - 500) / 500 * 255 = 127.5 -> 128
    assert tuple(out[1, 2]) == turbo(255)  # clipped
    assert not viz.depth_colormap(np.zeros((2, 2), np.float32)).any()
    auto = viz.depth_colormap(np.array([[400.0, 900.0]], np.float32))
    assert tuple(auto[0, 0]) == turbo(0) and tuple(auto[0, 1]) == turbo(255)


def test_overlay_masks_blends_by_hand():
    rgb = np.full((2, 2, 3), 100, np.uint8)
    red = np.array([[True, False], [False, False]])
    blue = np.array([[True, True], [False, False]])
    out = viz.overlay_masks(rgb, [red, blue], alpha=0.5, colors=[(255, 0, 0), (0, 0, 255)])
    # pixel (0, 0): red first -> (177.5, 50, 50), then blue over it -> (88.75, 25, 152.5)
    assert out[0, 0].tolist() == [89, 25, 152]
    assert out[0, 1].tolist() == [50, 50, 178]
    assert out[1].tolist() == [[100, 100, 100]] * 2
    assert rgb.max() == 100  # input untouched
    with pytest.raises(ValueError, match="does not match"):
        viz.overlay_masks(rgb, [np.zeros((3, 3), bool)])


def test_tile_layout_and_gray_images():
    a = np.full((2, 3, 3), 10, np.uint8)
    b = np.full((3, 2), 20, np.uint8)  # gray
    c = np.full((1, 1, 3), 30, np.uint8)
    out = viz.tile([a, b, c], cols=2, gap=1, background=255)
    assert out.shape == (3 + 1 + 3, 3 + 1 + 3, 3)  # cells 3 x 3
    assert (out[0:2, 0:3] == 10).all() and (out[2, 0:3] == 255).all()
    assert (out[0:3, 4:6] == 20).all() and (out[0:3, 6] == 255).all() and (out[:, 3] == 255).all()
    assert (out[4, 0] == 30).all() and (out[4, 1] == 255).all()
    labelled = viz.tile([np.zeros((40, 120, 3), np.uint8)], cols=1, labels=["hi"])
    assert labelled[2:14, 4:20].max() == 255  # white text on the dark strip
    with pytest.raises(ValueError):
        viz.tile([a], cols=1, labels=["x", "y"])


def test_draw_pose_traces_the_silhouette():
    cam = CameraIntrinsics(572.4, 573.6, 159.5, 119.5, 320, 240)
    frame, mask = box_scene_frame(camera=cam)  # analytic front face of the box at the identity pose
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
    rgb = np.zeros((240, 320, 3), np.uint8)
    out = viz.draw_pose(rgb, box_model(1).mesh, pose, cam, color=(0, 255, 0), thickness=1)
    drawn = (out != 0).any(axis=2)
    assert not rgb.any()  # input untouched
    boundary = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    near = cv2.dilate(boundary.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert drawn.sum() >= 0.9 * boundary.sum()
    assert not (drawn & ~near).any()  # only around the silhouette's edge (anti-aliasing: 2 px)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert not drawn[inner].any()
    assert (out[drawn][:, [0, 2]] == 0).all()  # green
    behind = Pose(np.eye(3), np.array([0.0, 0.0, -500.0]))
    assert np.array_equal(viz.draw_pose(rgb, box_model(1).mesh, behind, cam), rgb)


def test_palette_is_distinct():
    p = viz.palette(8)
    assert p.shape == (8, 3) and len({tuple(c) for c in p}) == 8
