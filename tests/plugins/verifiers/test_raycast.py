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
    """The compiled pass (plugins/verifiers/_shade.py) repeats numpy's types and summation order."""
    from posekit.plugins.verifiers.raycast import _shade_kernel

    if _shade_kernel() is None:
        pytest.skip("numba does not import here")
    rng = np.random.default_rng(1)
    mesh = cylinder(texture=label_texture()) if kind == "texture" else cylinder()
    if kind == "colours":
        from dataclasses import replace

        mesh = replace(mesh, vertex_colors=rng.integers(0, 256, (len(mesh.vertices), 3)).astype(np.uint8))
    poses = np.stack([base_pose(float(z)).matrix @ about_z(float(a)) @ _tilt(float(b))
                      for z, a, b in zip(rng.uniform(300, 700, 8), rng.uniform(0, 360, 8), rng.uniform(-60, 60, 8))])
    cam = CAMERA
    u, v = pixel_grid(0, 0, CAMERA.width, CAMERA.height, 0.75)
    where = rng.random(u.shape) < 0.6
    for wh in (None, where):
        ref = TexturedRaycaster(mesh, kernels="numpy").render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses, where=wh)
        got = TexturedRaycaster(mesh).render(cam.fx, cam.fy, cam.cx, cam.cy, u, v, poses, where=wh, max_rays=20000)
        assert ref.hit.sum() > 2000  # enough of the model in view to tell
        for a, b in ((got.rgb, ref.rgb), (got.depth, ref.depth), (got.points, ref.points)):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="kernels must be"):
        TexturedRaycaster(mesh, kernels="cuda")


def _tilt(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    out = np.eye(4)
    out[1:3, 1:3] = [[c, -s], [s, c]]
    return out
