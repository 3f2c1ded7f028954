"""The path-traced colour images (mitsuba 3) against posekit's raycaster and hand-worked values."""
from __future__ import annotations

import json

import numpy as np
import pytest

from posekit.errors import PosekitError
from posekit.render import Light, Renderer
from posekit.synth.pathtrace import PathTraceSettings, check_camera, pathtrace
from posekit.types import CameraIntrinsics, Mesh, Pose

mi = pytest.importorskip("mitsuba", reason="mitsuba 3 (posekit[pathtrace]) is not installed")

# An off-centre principal point, so that a wrong sign or unit of the offset shows.
CAM = CameraIntrinsics(250.0, 250.0, 150.0, 130.0, 320, 240)
FACING = Pose(np.diag([1.0, -1.0, -1.0]), np.array([30.0, 20.0, 800.0]))  # the quad's front towards the camera
QUAD_V = np.array([[-100, -50, 0], [100, -50, 0], [100, 50, 0], [-100, 50, 0]], np.float32)
QUAD_F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _quad(**kw) -> Mesh:
    return Mesh(QUAD_V, QUAD_F, **kw)


def _textured() -> Mesh:
    # Left half red, right half blue; the top rows (high v, as PLY files have it) add green.
    tex = np.zeros((32, 64, 3), np.uint8)
    tex[:, :32] = (200, 30, 30)
    tex[:, 32:] = (30, 30, 200)
    tex[:16, :, 1] = 200
    return _quad(uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32), texture=tex)


def _matte(**kw) -> PathTraceSettings:
    return PathTraceSettings(spp=kw.pop("spp", 8), max_depth=2, gloss=0.0, **kw)


def test_the_pixels_it_covers_are_the_raycasters():
    mesh = _textured()
    ray = Renderer({0: mesh}).render(CAM, [(0, FACING)], colour=True, lights=[Light((0, 0, 1), 0.8)], ambient=0.0)
    _, alpha = pathtrace([mesh], [FACING], CAM, [Light((0, 0, 1), 0.8)], 0.0, settings=_matte())
    hit, cov = ray.instance >= 0, alpha > 0.5
    assert (hit & cov).sum() / (hit | cov).sum() > 0.98
    for a, b in ((hit, cov),):
        ya, xa = np.nonzero(a)
        yb, xb = np.nonzero(b)
        # The quad spans 200 x 100 mm at 800 mm, f 250: 62.5 x 31.25 px about (150 + 9.4, 130 + 6.25).
        assert abs(xa.min() - xb.min()) <= 1 and abs(xa.max() - xb.max()) <= 1
        assert abs(ya.min() - yb.min()) <= 1 and abs(ya.max() - yb.max()) <= 1
    assert abs(0.5 * (xb.min() + xb.max()) - (150 + 250 * 30 / 800)) <= 1.0
    assert abs(0.5 * (yb.min() + yb.max()) - (130 + 250 * 20 / 800)) <= 1.0


def test_the_texture_is_where_the_raycaster_puts_it():
    mesh = _textured()
    light = [Light((0, 0, 1), 0.8)]
    ray = Renderer({0: mesh}).render(CAM, [(0, FACING)], colour=True, lights=light, ambient=0.0)
    rgb, alpha = pathtrace([mesh], [FACING], CAM, light, 0.0, settings=_matte())
    inside = (ray.instance >= 0) & (alpha > 0.99)
    ys, xs = np.nonzero(inside)
    cy, cx = ys.mean(), xs.mean()
    Y, X = np.mgrid[: CAM.height, : CAM.width]
    for quadrant in ((X < cx - 4) & (Y < cy - 4), (X > cx + 4) & (Y < cy - 4),
                     (X < cx - 4) & (Y > cy + 4), (X > cx + 4) & (Y > cy + 4)):
        sel = inside & quadrant
        assert sel.sum() > 50
        strong_ray = ray.rgb[sel].mean(0) > 100
        strong_pt = rgb[sel].mean(0) > 100
        assert np.array_equal(strong_ray, strong_pt)


def test_a_lit_surface_has_the_worked_out_value():
    # A matte plane of colour c facing a light of intensity I: linear radiance (c / 255)^2.2 x I,
    # shown with gamma 1 / 2.2: 255 x ((c / 255)^2.2 x I)^(1 / 2.2).
    col = np.array([200, 100, 50], np.uint8)
    mesh = _quad(vertex_colors=np.tile(col, (4, 1)))
    rgb, alpha = pathtrace([mesh], [FACING], CAM, [Light((0, 0, 1), 0.8)], 0.0, settings=_matte())
    inside = alpha > 0.999
    expected = 255 * ((col / 255.0) ** 2.2 * 0.8) ** (1 / 2.2)
    assert np.abs(rgb[inside].mean(0) - expected).max() < 1.5
    # Ambient light alone (a uniform sky, nothing in the way) gives albedo x ambient likewise.
    rgb, alpha = pathtrace([mesh], [FACING], CAM, [], 0.5, settings=_matte(spp=64))
    expected = 255 * ((col / 255.0) ** 2.2 * 0.5) ** (1 / 2.2)
    assert np.abs(rgb[alpha > 0.999].mean(0) - expected).max() < 2.0


def test_an_object_casts_a_shadow_that_the_raycaster_does_not():
    # A small gray quad 100 mm in front of a big one, the light from the camera's side but slanted:
    # its shadow falls on the big quad, which the raycaster lights evenly.
    big = Mesh(QUAD_V * 3, QUAD_F, vertex_colors=np.full((4, 3), 180, np.uint8))
    small = Mesh(QUAD_V * 0.3, QUAD_F, vertex_colors=np.full((4, 3), 180, np.uint8))
    back = Pose(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 900.0]))
    front = Pose(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 800.0]))
    light = [Light((0.4, 0.0, 1.0), 0.9)]
    ray = Renderer({0: big, 1: small}).render(CAM, [(0, back), (1, front)], colour=True, lights=light, ambient=0.0)
    rgb, _ = pathtrace([big, small], [back, front], CAM, light, 0.0, settings=_matte())
    on_big = ray.instance == 0
    # The shadow lies 100 mm x 0.4 = 40 mm to the +x side of the small quad: (40 / 900) x 250 = 11 px.
    ys, xs = np.nonzero(ray.instance == 1)
    shadow = np.zeros_like(on_big)
    shadow[ys.min():ys.max() + 1, xs.max() + 3:xs.max() + 9] = True
    shadow &= on_big
    lit = on_big.copy()
    lit[:, : xs.max() + 40] = False
    assert shadow.sum() > 20 and lit.sum() > 200
    assert np.ptp(ray.rgb[on_big].mean(1)) < 2  # the raycaster: one value on the whole plane
    assert rgb[shadow].mean() < 0.2 * rgb[lit].mean()


def test_the_same_seed_gives_the_same_image_and_the_exposure_meets_its_mean():
    mesh = _textured()
    light = [Light((0, 0, 1), 0.8)]
    back = np.full((CAM.height, CAM.width, 3), 90, np.uint8)
    a, _ = pathtrace([mesh], [FACING], CAM, light, 0.3, back, settings=PathTraceSettings(spp=4), seed=5)
    b, _ = pathtrace([mesh], [FACING], CAM, light, 0.3, back, settings=PathTraceSettings(spp=4), seed=5)
    c, _ = pathtrace([mesh], [FACING], CAM, light, 0.3, back, settings=PathTraceSettings(spp=4), seed=6)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # ... whatever the number of render threads (synth's worker processes render with one each).
    for threads in (1, 2):
        e, _ = pathtrace([mesh], [FACING], CAM, light, 0.3, back, settings=PathTraceSettings(spp=4, threads=threads),
                         seed=5)
        assert np.array_equal(a, e)
    # A quad filling a quarter of the image, so that a mean of 100 over a background of 90 is reachable.
    wide = Mesh(QUAD_V * 3, QUAD_F, uv=mesh.uv, texture=mesh.texture)
    d, alpha = pathtrace([wide], [FACING], CAM, light, 0.3, back, settings=PathTraceSettings(spp=4), seed=5,
                         mean_brightness=100.0)
    assert abs(d.mean() - 100.0) < 1.0
    assert np.all(d[alpha == 0] == 90)  # the background is shown as it is


def test_cameras_and_settings_it_cannot_render_are_refused():
    assert check_camera(CameraIntrinsics(572.4, 573.6, 325.3, 242.0, 640, 480)) == pytest.approx(573.0)
    with pytest.raises(PosekitError, match="square pixels"):
        check_camera(CameraIntrinsics(500.0, 520.0, 320.0, 240.0, 640, 480))
    for bad in (dict(spp=0), dict(max_depth=1), dict(gloss=1.5), dict(threads=-1)):
        with pytest.raises(ValueError):
            PathTraceSettings(**bad)


def test_synth_pathtraced_keeps_the_raycast_depth_masks_and_poses(tmp_path):
    from posekit.synth import generate
    from posekit.synth.profiles import SplitSize

    sizes = {"test": SplitSize(1, 1)}
    generate("icbin-like", tmp_path / "ray", seed=2, sizes=sizes, width=160, height=120, progress=False)
    generate("icbin-like", tmp_path / "pt", seed=2, sizes=sizes, width=160, height=120, progress=False,
             pathtraced=PathTraceSettings(spp=2, threads=1))
    ray, pt = tmp_path / "ray" / "test" / "000001", tmp_path / "pt" / "test" / "000001"
    for rel in ["scene_gt.json", "scene_camera.json", "depth/000000.png"] + \
            sorted(str(p.relative_to(ray)) for p in (ray / "mask_visib").iterdir()):
        assert (ray / rel).read_bytes() == (pt / rel).read_bytes(), rel
    assert (ray / "rgb" / "000000.png").read_bytes() != (pt / "rgb" / "000000.png").read_bytes()
    info = json.loads((tmp_path / "pt" / "posekit_synth.json").read_text())
    assert info["colour"]["spp"] == 2 and "mitsuba" in info["colour"]["renderer"]
    assert "colour" not in json.loads((tmp_path / "ray" / "posekit_synth.json").read_text())


def test_synth_without_mitsuba_names_the_package(tmp_path, monkeypatch):
    import posekit.synth.pathtrace as pt
    from posekit.synth import generate
    from posekit.synth.profiles import SplitSize

    monkeypatch.setattr(pt, "available", lambda: False)
    with pytest.raises(PosekitError, match=r"posekit\[pathtrace\]"):
        generate("icbin-like", tmp_path / "pt", seed=2, sizes={"test": SplitSize(1, 1)}, width=160, height=120,
                 progress=False, pathtraced=PathTraceSettings(spp=2))
    assert not (tmp_path / "pt" / "test").exists()


def test_models_mode_pathtraces_train_pbr_with_the_same_geometry(tiny_datasets, tmp_path):
    from posekit.datasets import BopDataset
    from posekit.synth import generate_from_models
    from posekit.synth.profiles import SplitSize

    src = tiny_datasets("icbin-like")
    sizes = {"train_pbr": SplitSize(1, 1)}
    lit = BopDataset(generate_from_models(src / "models", tmp_path / "lit", 3, sizes=sizes, progress=False).root)
    pt = BopDataset(generate_from_models(src / "models", tmp_path / "pt", 3, sizes=sizes, progress=False,
                                         pathtraced=PathTraceSettings(spp=2, threads=1)).root)
    a, b = lit.split("train_pbr"), pt.split("train_pbr")
    key = a.image_keys()[0]
    fa, fb = a.frame(*key), b.frame(*key)
    np.testing.assert_array_equal(fa.depth, fb.depth)
    assert [g.obj_id for g in a.gt(*key)] == [g.obj_id for g in b.gt(*key)]
    for g in a.gt(*key):
        np.testing.assert_array_equal(a.mask(*key, g.gt_index), b.mask(*key, g.gt_index))
    assert np.abs(fa.rgb.astype(int) - fb.rgb).mean() > 5
