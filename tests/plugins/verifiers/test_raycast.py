"""Batched textured ray casting against posekit.render.Renderer (an independent renderer)."""
from __future__ import annotations

import numpy as np
import pytest

from posekit.plugins.verifiers.raycast import TexturedRaycaster, pixel_grid
from posekit.render import Renderer
from posekit.types import Pose

from .scenes import CAMERA, about_z, base_pose, cylinder, label_texture


def test_batch_matches_the_renderer_and_reports_model_points():
    mesh = cylinder(texture=label_texture())
    poses = [Pose.from_matrix(base_pose(500.0).matrix @ about_z(a)) for a in (0.0, 50.0, 130.0)]
    u, v = pixel_grid(0, 0, CAMERA.width, CAMERA.height)
    cam = CAMERA
    batch = TexturedRaycaster(mesh).render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, np.stack([p.matrix for p in poses]))
    renderer = Renderer({1: mesh})
    for k, pose in enumerate(poses):
        ref = renderer.render(cam, [(1, pose)], colour=True)
        hit = batch.hit[k]
        assert (hit != (ref.depth > 0)).mean() < 0.002  # silhouettes agree up to edge pixels
        both = hit & (ref.depth > 0)
        assert np.abs(batch.depth[k][both] - ref.depth[both]).max() < 0.05  # mm
        # the hit points, moved by the pose, project back onto their pixels at their depth
        X = batch.points[k][both].astype(np.float64)
        C = X @ pose.R.T + pose.t
        np.testing.assert_allclose(C[:, 2], batch.depth[k][both], atol=0.05)
        np.testing.assert_allclose(cam.fx * C[:, 0] / C[:, 2] + cam.cx, u[both], atol=0.05)
        # the same texels: both scale one albedo by a grey shading, so the chromaticities agree
        a = batch.rgb[k][both].astype(float) + 1.0
        b = ref.rgb[both].astype(float) + 1.0
        diff = np.abs(a / a.sum(1, keepdims=True) - b / b.sum(1, keepdims=True)).max(1)
        assert np.median(diff) < 0.01 and np.quantile(diff, 0.9) < 0.05


def test_window_resampled_grid():
    u, v = pixel_grid(10, 20, 110, 70, 0.5)
    assert u.shape == (25, 50)
    # crop pixel (0, 0) covers image pixels 10..11: its centre is 10.5
    assert u[0, 0] == 10.5 and v[0, 0] == 20.5 and u[0, -1] == 108.5


def test_where_casts_only_those_pixels_and_leaves_the_rest_empty():
    mesh = cylinder(texture=label_texture())
    poses = np.stack([(base_pose(500.0).matrix @ about_z(a)) for a in (0.0, 70.0)])
    cam = CAMERA
    u, v = pixel_grid(0, 0, CAMERA.width, CAMERA.height, 0.5)
    caster = TexturedRaycaster(mesh)
    full = caster.render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses)
    rows, cols = np.nonzero(full.hit.any(axis=0))
    where = np.zeros(u.shape, bool)
    where[rows.min(): (rows.min() + rows.max()) // 2, cols.min() - 3: (cols.min() + cols.max()) // 2] = True
    where[0, 0] = True  # outside the silhouette: cast, no hit
    part = caster.render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses, where=where)
    assert full.hit[:, where].any() and full.hit[:, ~where].any()  # the area cuts through the silhouettes
    for a, b in ((part.rgb, full.rgb), (part.depth, full.depth), (part.points, full.points)):
        np.testing.assert_array_equal(a[:, where], b[:, where])
        assert not a[:, ~where].any()
    none = caster.render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses, where=np.zeros(u.shape, bool))
    assert none.depth.shape == full.depth.shape and not none.hit.any()


@pytest.mark.parametrize("kind", ["texture", "colours", "gray"])
def test_the_compiled_shading_gives_the_numpy_renders_bit_for_bit(kind):
    """The compiled shading pass (plugins/verifiers/_shade.py) repeats numpy's types and summation order."""
    from posekit.plugins.verifiers.raycast import _shade_kernel

    if _shade_kernel() is None:
        pytest.skip("numba does not import here")
    rng = np.random.default_rng(1)
    mesh, poses = _mesh_and_poses(kind, rng)
    cam = CAMERA
    u, v = pixel_grid(0, 0, CAMERA.width, CAMERA.height, 0.75)
    where = rng.random(u.shape) < 0.6
    for wh in (None, where):
        ref = TexturedRaycaster(mesh, kernels="numpy").render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses, where=wh)
        got = TexturedRaycaster(mesh, kernels="cast").render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses, where=wh,
                                                             max_rays=20000)
        assert ref.hit.sum() > 2000  # enough of the model in view to tell
        for a, b in ((got.rgb, ref.rgb), (got.depth, ref.depth), (got.points, ref.points)):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="kernels must be one of auto, cast, numpy"):
        TexturedRaycaster(mesh, kernels="cuda")


def _mesh_and_poses(kind: str, rng: np.random.Generator):
    """The cylinder (textured, vertex-coloured from ``rng``, or gray) and 8 random poses in front of the camera."""
    mesh = cylinder(texture=label_texture()) if kind == "texture" else cylinder()
    if kind == "colours":
        from dataclasses import replace

        mesh = replace(mesh, vertex_colors=rng.integers(0, 256, (len(mesh.vertices), 3)).astype(np.uint8))
    poses = np.stack([base_pose(float(z)).matrix @ about_z(float(a)) @ _tilt(float(b))
                      for z, a, b in zip(rng.uniform(300, 700, 8), rng.uniform(0, 360, 8), rng.uniform(-60, 60, 8))])
    return mesh, poses


def _count_casts(monkeypatch) -> list:
    """The pose counts of every ray cast a TexturedRaycaster makes from now on (the cast still runs)."""
    cast = []
    real = TexturedRaycaster._cast_compiled
    monkeypatch.setattr(TexturedRaycaster, "_cast_compiled", lambda self, shade, dirs, poses, *a: (
        cast.append(len(poses)), real(self, shade, dirs, poses, *a))[1])
    return cast


def _tilt(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    out = np.eye(4)
    out[1:3, 1:3] = [[c, -s], [s, c]]
    return out


@pytest.mark.parametrize("kind", ["texture", "colours"])
def test_the_rasterised_renders_are_the_ray_cast_ones(kind):
    """The default (compiled z-buffer, then the same shading) against open3d's ray cast, pixel for pixel."""
    from posekit.plugins.verifiers.raycast import _raster_kernel

    if _raster_kernel() is None:
        pytest.skip("numba does not import here")
    rng = np.random.default_rng(2)
    mesh, poses = _mesh_and_poses(kind, rng)
    cam = CAMERA
    # the whole image at 0.75, and a window resized by a step that is no simple fraction (a crop's)
    for u, v in (pixel_grid(0, 0, cam.width, cam.height, 0.75), pixel_grid(60, 40, 291, 217, 160 / 231)):
        where = rng.random(u.shape) < 0.7
        for wh in (None, where):
            ref = TexturedRaycaster(mesh, kernels="cast").render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses, where=wh)
            got = TexturedRaycaster(mesh).render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses, where=wh)
            assert ref.hit.sum() > 2000
            # the same pixels hit, up to centres on the silhouette's edge
            assert (ref.hit ^ got.hit).sum() <= 0.001 * ref.hit.sum()
            both = ref.hit & got.hit
            # depth and model points to the cast's float32 rounding (about 1e-5 of the distance)
            np.testing.assert_allclose(got.depth[both], ref.depth[both], atol=0.01)
            np.testing.assert_allclose(got.points[both], ref.points[both], atol=0.01)
            # the same colours but where a texel or a rounding boundary falls between the two
            diff = np.abs(got.rgb[both].astype(int) - ref.rgb[both].astype(int)).max(axis=1)
            assert (diff > 1).mean() < 0.001
            if wh is not None:
                assert not got.hit[:, ~wh].any()


def test_a_pose_behind_the_camera_plane_is_ray_cast(monkeypatch):
    """A vertex at or behind z = 0 cannot be projected: that pose falls back to the ray cast."""
    from posekit.plugins.verifiers.raycast import _raster_kernel

    if _raster_kernel() is None:
        pytest.skip("numba does not import here")
    cast = _count_casts(monkeypatch)
    mesh = cylinder(texture=label_texture())
    near = base_pose(20.0).matrix  # the cylinder (radius 30, length 80) reaches 10 mm behind the camera plane
    poses = np.stack([base_pose(500.0).matrix, near])
    cam = CAMERA
    u, v = pixel_grid(0, 0, cam.width, cam.height, 0.5)
    ref = TexturedRaycaster(mesh, kernels="cast").render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses)
    cast.clear()
    got = TexturedRaycaster(mesh).render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses)
    assert cast == [1]  # the near pose alone was cast
    assert ref.hit[1].sum() > 100
    # pose 1 is the cast's (a one-pose cast: its float32 rays may round apart from the batch's by 1e-6 mm)
    np.testing.assert_array_equal(got.hit[1], ref.hit[1])
    np.testing.assert_allclose(got.depth[1], ref.depth[1], atol=1e-4)
    assert (np.abs(got.rgb[1].astype(int) - ref.rgb[1].astype(int)) > 1).mean() < 0.001


def test_pixels_off_a_regular_grid_are_ray_cast(monkeypatch):
    """The rasteriser samples a regular grid of pixel centres; other pixel coordinates go to the ray cast."""
    from posekit.plugins.verifiers.raycast import _raster_kernel, _regular_grid

    if _raster_kernel() is None:
        pytest.skip("numba does not import here")
    u, v = pixel_grid(60, 40, 291, 217, 160 / 231)
    assert _regular_grid(u, v)[4:] == (u.shape[1], u.shape[0])
    jitter = u.copy()
    jitter[3, 5] += 0.25
    assert _regular_grid(jitter, v) is None and _regular_grid(u[:, ::-1], v) is None
    cast = _count_casts(monkeypatch)
    mesh = cylinder(texture=label_texture())
    poses = np.stack([base_pose(500.0).matrix])
    cam = CAMERA
    TexturedRaycaster(mesh).render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses)
    assert cast == []
    TexturedRaycaster(mesh).render(cam.fx, cam.fy, cam.cx, cam.cy, jitter, v, poses)
    assert cast == [1]
