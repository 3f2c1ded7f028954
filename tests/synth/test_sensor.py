"""The depth sensor model on rendered planes and hand-made step images."""
from __future__ import annotations

import math

import numpy as np
import pytest

from posekit.datasets import rotation_about_axis
from posekit.render import Renderer
from posekit.synth.sensor import DepthSensor, color_noise
from posekit.types import CameraIntrinsics, Mesh, Pose

CAM = CameraIntrinsics(572.4, 573.6, 159.5, 119.5, 320, 240)
PLAIN = DepthSensor(holes=0.0, edge_dropout=0.0, shadow_dropout=0.0)


def plane(size: float = 8000.0) -> Mesh:
    h = size / 2
    v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))


def render_plane(z: float, tilt_deg: float = 0.0):
    R = rotation_about_axis(math.radians(tilt_deg), (1, 0, 0))[0]
    return Renderer({0: plane()}).render(CAM, [(0, Pose(R, [0.0, 0.0, z]))], colour=False)


def test_noise_grows_with_distance_as_modelled():
    stds = {}
    for z in (500.0, 1500.0):
        out = render_plane(z)
        assert (out.depth > 0).all()
        measured = PLAIN.measure(out.depth, out.normals, CAM, np.random.default_rng(0))
        err = (measured - out.depth)[measured > 0]
        expected = PLAIN.sigma(out.depth, PLAIN.incidence(out.normals, CAM))[measured > 0]
        assert abs(err.mean()) < 0.05
        # sigma = 0.5 mm + 1.5 mm/m^2 z^2: 0.875 mm at 0.5 m, 3.875 mm at 1.5 m (plus a little off-axis).
        assert err.std() == pytest.approx(np.sqrt((expected**2).mean()), rel=0.03)
        stds[z] = err.std()
    assert stds[500.0] == pytest.approx(0.875, rel=0.06) and stds[1500.0] == pytest.approx(3.875, rel=0.06)


def test_grazing_angles_lose_depth():
    kept, angles = [], []
    for tilt in (30.0, 60.0, 75.0, 80.0, 86.0):
        out = render_plane(700.0, tilt)
        seen = (out.depth > 300) & (out.depth < 1500)  # well inside the range limits
        measured = PLAIN.measure(out.depth, out.normals, CAM, np.random.default_rng(1))
        kept.append(measured[seen] > 0)
        angles.append(np.degrees(PLAIN.incidence(out.normals, CAM))[seen])
    kept, angles = np.concatenate(kept), np.concatenate(angles)
    assert kept[angles < 70].all()  # head-on enough: every pixel measured (noise aside)
    assert not kept[angles > 84.5].any()  # grazing: the pattern does not come back
    ramp = kept[(angles > 77) & (angles < 79)].mean()  # halfway along the 72..84 degree ramp
    assert 0.35 < ramp < 0.65


def test_incidence_angle_of_a_tilted_plane_at_the_centre():
    out = render_plane(800.0, 40.0)
    angle = PLAIN.incidence(out.normals, CAM)
    assert math.degrees(angle[120, 160]) == pytest.approx(40.0, abs=0.3)  # the central ray is the optical axis


def step_image(z_near: float = 600.0, z_far: float = 900.0) -> np.ndarray:
    depth = np.full((CAM.height, CAM.width), z_far, np.float32)
    depth[80:160, 150:200] = z_near
    return depth


def test_projector_shadow_width():
    sensor = DepthSensor(baseline_mm=75.0)
    shadow = sensor.shadow(step_image(), CAM)
    # f b (1/z_near - 1/z_far) = 572.4 * 75 * (1/600 - 1/900) = 23.85 px left of the near box.
    row = shadow[120]
    assert not row[150:].any()
    assert row[127:150].all() and not row[:126].any()
    assert not shadow[:80].any() and not shadow[160:].any()


def test_edge_dropout_holes_range_and_quantisation():
    depth = step_image()
    normals = np.zeros((*depth.shape, 3), np.float32)
    normals[..., 2] = -1.0
    sensor = DepthSensor(edge_dropout=1.0, shadow_dropout=0.0, holes=0.0, depth_scale=0.1)
    out = sensor.measure(depth, normals, CAM, np.random.default_rng(2))
    assert (out[79:81, 150:200] == 0).all() and (out[120, 148:152] == 0).all()  # both sides of the jump, dilated
    assert (out[10:60, 10:100] > 0).all()
    assert np.allclose(out / 0.1, np.round(out / 0.1), atol=1e-3)
    far = DepthSensor(max_mm=800.0, holes=0.0).measure(depth, normals, CAM, np.random.default_rng(2))
    assert (far[depth > 850] == 0).all()
    holes = DepthSensor(holes=20.0, edge_dropout=0.0, shadow_dropout=0.0).measure(
        depth, normals, CAM, np.random.default_rng(3))
    assert 0.001 < (holes == 0).mean() < 0.2


def test_measure_is_seeded():
    out = render_plane(700.0)
    a = DepthSensor().measure(out.depth, out.normals, CAM, np.random.default_rng(5))
    b = DepthSensor().measure(out.depth, out.normals, CAM, np.random.default_rng(5))
    c = DepthSensor().measure(out.depth, out.normals, CAM, np.random.default_rng(6))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_color_noise_keeps_the_image_close():
    rgb = np.full((60, 80, 3), 128, np.uint8)
    out = color_noise(rgb, np.random.default_rng(0), sigma=2.0)
    assert out.dtype == np.uint8 and out.shape == rgb.shape
    assert abs(out.astype(float).mean() - 128) < 128 * 0.09  # white balance within 8 %
    assert 1.0 < (out.astype(float) - out.astype(float).mean((0, 1))).std() < 3.0
