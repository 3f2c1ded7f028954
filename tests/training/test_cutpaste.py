"""Cut-and-paste images: exact masks, occlusion, limits, determinism, backgrounds, crop sources."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from posekit.datasets import BopDataset
from posekit.errors import TrainingError
from posekit.training.cutpaste import (
    BackgroundSource,
    Crop,
    CutPasteGenerator,
    Placement,
    Sample,
    clutter_meshes,
    compose,
    crops_from_split,
    inpaint_objects,
    primitive_meshes,
    procedural_background,
    render_crops,
)

W, H = 96, 64


def square(obj_id: int, size: int, colour) -> Crop:
    return Crop(obj_id, np.full((size, size, 3), colour, np.uint8), np.ones((size, size), bool), W)


def disc(obj_id: int, radius: int, colour) -> Crop:
    v, u = np.mgrid[0: 2 * radius + 1, 0: 2 * radius + 1]
    mask = (u - radius) ** 2 + (v - radius) ** 2 <= radius**2
    # The surround has the object's colour too, as render_crops fills it (bilinear warping mixes it in).
    return Crop(obj_id, np.full(mask.shape + (3,), colour, np.uint8), mask, W)


def test_masks_are_exactly_the_pasted_pixels():
    bg = np.zeros((H, W, 3), np.uint8)
    crops = [square(1, 16, (255, 0, 0)), square(2, 12, (0, 255, 0)), disc(3, 9, (0, 0, 255))]
    placements = [Placement(crops[0], (20.0, 20.0), 1.3, 37.0), Placement(crops[1], (60.0, 30.0), 0.8, 80.0),
                  Placement(crops[2], (75.0, 45.0), 1.0, 10.0)]
    s = compose(bg, placements)
    assert list(s.obj_ids) == [1, 2, 3]
    masks = s.masks
    for mask, colour in zip(masks, [(255, 0, 0), (0, 255, 0), (0, 0, 255)]):
        assert mask.sum() > 50
        np.testing.assert_array_equal(s.image[mask], np.broadcast_to(colour, (int(mask.sum()), 3)))
    untouched = ~masks.any(0)
    assert (s.image[untouched] == 0).all()
    # The rotated square covers about (16 * 1.3)^2 pixels.
    assert abs(masks[0].sum() - (16 * 1.3) ** 2) < 0.1 * (16 * 1.3) ** 2


def test_later_pastes_occlude_earlier_ones():
    bg = np.full((H, W, 3), 7, np.uint8)
    a, b = square(1, 20, (200, 0, 0)), square(2, 20, (0, 200, 0))
    # Unrotated 20 x 20 squares, the second shifted 10 px right: it hides half of the first.
    s = compose(bg, [Placement(a, (30.5, 30.5), 1.0, 0.0), Placement(b, (40.5, 30.5), 1.0, 0.0)])
    m = s.masks
    assert m[0].sum() == 200 and m[1].sum() == 400
    assert not (m[0] & m[1]).any()
    np.testing.assert_array_equal(s.boxes(), [[21, 21, 31, 41], [31, 21, 51, 41]])


def test_mostly_hidden_instances_are_dropped():
    bg = np.zeros((H, W, 3), np.uint8)
    a, b = square(1, 10, (200, 0, 0)), square(2, 20, (0, 200, 0))
    s = compose(bg, [Placement(a, (30.5, 30.5), 1.0, 0.0), Placement(b, (38.5, 30.5), 1.0, 0.0)])
    # Square 1 keeps a 3 x 10 strip (30 % of its pixels): kept at min_visible 0.25, dropped at 0.5.
    assert list(s.obj_ids) == [1, 2] and s.masks[0].sum() == 30
    s = compose(bg, [Placement(a, (30.5, 30.5), 1.0, 0.0), Placement(b, (38.5, 30.5), 1.0, 0.0)], min_visible=0.5)
    assert list(s.obj_ids) == [2]
    assert (s.instance_map >= -1).all() and s.instance_map.max() == 0


def test_crop_outside_the_image_is_skipped():
    s = compose(np.zeros((H, W, 3), np.uint8), [Placement(square(1, 8, (9, 9, 9)), (500.0, 500.0), 1.0, 0.0)])
    assert len(s.obj_ids) == 0 and (s.instance_map == -1).all()


def test_generator_is_deterministic_and_pastes_at_most_max_objects():
    crops = [square(1, 10, (250, 10, 10)), disc(2, 6, (10, 250, 10))]
    gen = CutPasteGenerator(crops, (W, H), max_objects=20, seed=3)
    a, b = gen(5), gen(5)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.instance_map, b.instance_map)
    assert not np.array_equal(gen(6).image, a.image)
    assert not np.array_equal(CutPasteGenerator(crops, (W, H), 20, seed=4)(5).image, a.image)
    counts = [len(gen.placements(np.random.default_rng(i))) for i in range(200)]
    assert max(counts) == 20 and min(counts) >= 1
    assert all(len(gen(i).obj_ids) <= 20 for i in range(20))
    assert {int(o) for i in range(20) for o in gen(i).obj_ids} == {1, 2}


def test_generator_needs_crops():
    with pytest.raises(TrainingError, match="crops"):
        CutPasteGenerator([], (W, H))


def test_procedural_backgrounds_vary_and_have_the_size():
    imgs = [procedural_background(np.random.default_rng(i), W, H) for i in range(12)]
    assert all(i.shape == (H, W, 3) and i.dtype == np.uint8 for i in imgs)
    assert len({i.tobytes() for i in imgs}) == 12
    np.testing.assert_array_equal(procedural_background(np.random.default_rng(2), W, H), imgs[2])


def test_background_folder(tmp_path):
    img = np.zeros((50, 200, 3), np.uint8)
    img[:, :100] = (0, 0, 255)  # BGR red on the left half
    cv2.imwrite(str(tmp_path / "a.png"), img)
    out = BackgroundSource(tmp_path)(np.random.default_rng(0), W, H)
    assert out.shape == (H, W, 3)
    assert set(np.unique(out[..., 1])) <= set(range(0, 3))  # only red and black, never green
    with pytest.raises(TrainingError, match="not found"):
        BackgroundSource(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrainingError, match="no images"):
        BackgroundSource(tmp_path / "empty")


def test_sample_masks_and_boxes():
    ids = np.full((5, 6), -1, np.int16)
    ids[1:3, 2:5] = 0
    ids[4, 0] = 1
    s = Sample(np.zeros((5, 6, 3), np.uint8), ids, np.array([7, 9]))
    assert s.masks.shape == (2, 5, 6) and s.masks[0].sum() == 6 and s.masks[1].sum() == 1
    np.testing.assert_array_equal(s.boxes(), [[2, 1, 5, 3], [0, 4, 1, 5]])


def test_crops_from_split_match_the_gt_masks(tiny_root):
    split = BopDataset(tiny_root).split("train_pbr")
    crops = crops_from_split(split, [1, 2], per_object=3, min_visib=0.0, min_pixels=10)
    assert {c.obj_id for c in crops} == {1, 2}
    assert all(c.source_width == 128 and c.rgb.shape[:2] == c.mask.shape for c in crops)
    c = crops[0]
    # Every crop is some GT instance's visible mask inside its box.
    found = False
    for sid, im in split.image_keys():
        for g in split.gt(sid, im):
            x, y, w, h = (int(v) for v in g.bbox_visib)
            m = split.mask(sid, im, g.gt_index)[y: y + h, x: x + w]
            if m.shape == c.mask.shape and (m == c.mask).all():
                found = True
                np.testing.assert_array_equal(split.frame(sid, im).rgb[y: y + h, x: x + w], c.rgb)
    assert found


def test_render_crops(tiny_root):
    ds = BopDataset(tiny_root)
    crops = render_crops(ds.models(), ds.default_camera, [2], 3, seed=1)
    assert len(crops) == 3 and all(c.obj_id == 2 and c.mask.any() for c in crops)
    assert all(c.mask.shape == c.rgb.shape[:2] for c in crops)
    # Tight crops: the mask touches all four borders.
    for c in crops:
        assert c.mask[0].any() and c.mask[-1].any() and c.mask[:, 0].any() and c.mask[:, -1].any()


def test_inpainting_removes_the_object():
    img = np.zeros((40, 60, 3), np.uint8)
    img[:, :30] = (200, 100, 0)
    img[:, 30:] = (0, 100, 200)
    obj = np.zeros((40, 60), bool)
    obj[10:20, 5:15] = True
    img[obj] = (255, 255, 255)
    out = inpaint_objects(img, [obj], (60, 40))
    assert out.shape == (40, 60, 3)
    assert np.abs(out[obj].astype(int) - (200, 100, 0)).max() < 40  # filled from the left half's colour
    far = np.zeros_like(obj)
    far[30:, 40:] = True
    np.testing.assert_array_equal(out[far], img[far])


def test_scene_backgrounds_and_distractors():
    scene = np.full((30, 40, 3), 77, np.uint8)
    src = BackgroundSource(scenes=[scene], scene_fraction=1.0)
    out = src(np.random.default_rng(0), W, H)
    assert out.shape == (H, W, 3) and (out == 77).all()
    clutter = [disc(-1, 8, (250, 0, 250))]
    src = BackgroundSource(scenes=[scene], scene_fraction=1.0, distractors=clutter, max_distractors=3)
    outs = [src(np.random.default_rng(i), W, H) for i in range(10)]
    # Pasted (with a colour gain of 0.8-1.2), never labelled: magenta pixels or the scene's gray.
    magenta = [(o[..., 1] == 0) & (o[..., 0] == o[..., 2]) & (o[..., 0] >= 200) for o in outs]
    assert any(m.sum() > 50 for m in magenta)
    assert all(((o == 77).all(-1) | m).all() for o, m in zip(outs, magenta))


def test_primitive_distractors_render(tiny_root):
    ds = BopDataset(tiny_root)
    prims = primitive_meshes(np.random.default_rng(0), 3, 40.0)
    assert sorted(prims) == [-3, -2, -1]
    crops = render_crops(prims, ds.default_camera, list(prims), 1, distance_mm=(300.0, 400.0))
    assert len(crops) == 3 and all(c.mask.sum() > 50 for c in crops)


def test_clutter_distractors_are_seeded_and_sized_as_everyday_things(tiny_root):
    ds = BopDataset(tiny_root)
    clutter = clutter_meshes(np.random.default_rng(3), 6)
    again = clutter_meshes(np.random.default_rng(3), 6)
    assert sorted(clutter) == [-6, -5, -4, -3, -2, -1]
    for k, model in clutter.items():
        np.testing.assert_array_equal(model.mesh.vertices, again[k].mesh.vertices)
        extent = model.mesh.vertices.max(0) - model.mesh.vertices.min(0)
        assert model.diameter == pytest.approx(float(np.linalg.norm(extent)))
        assert 20.0 < model.diameter < 700.0  # mm: a ball of 50 mm to a large box of 300 x 300 x 250 mm
    # Not one-coloured primitives: textured or multi-coloured surfaces.
    assert any(m.mesh.texture is not None or len(np.unique(m.mesh.vertex_colors, axis=0)) > 1
               for m in clutter.values())
    crops = render_crops(clutter, ds.default_camera, list(clutter), 1, distance_mm=(600.0, 900.0))
    assert len(crops) == 6 and all(c.mask.sum() > 50 for c in crops)


def test_distractor_kind_is_checked_and_keeps_old_digests():
    from posekit.training.config import TrainConfig

    base = TrainConfig.preset("quick", "maskrcnn")
    assert base.distractor_kind == "primitives"
    clutter = TrainConfig.preset("quick", "maskrcnn", distractor_kind="clutter")
    assert clutter.setting == "custom" and clutter.digest() != base.digest()
    assert base.distractors_per_image == 6
    data = base.to_dict()
    del data["distractor_kind"], data["distractors_per_image"]  # a config saved before the options
    assert TrainConfig.from_dict(data).digest() == base.digest()
    with pytest.raises(TrainingError, match="distractor_kind.*primitives, clutter"):
        TrainConfig.preset("quick", "maskrcnn", distractor_kind="coco")
    with pytest.raises(TrainingError, match="distractors_per_image.*at least 0"):
        TrainConfig.preset("quick", "maskrcnn", distractors_per_image=-1)


def test_distractors_per_image_reaches_the_backgrounds(tiny_root):
    from posekit.training.config import TrainConfig
    from posekit.training.data import make_backgrounds

    ds = BopDataset(tiny_root)
    config = TrainConfig.preset("quick", "maskrcnn", input_size=(96, 64), distractors=3, distractors_per_image=11)
    assert make_backgrounds(ds, config, ds.obj_ids).max_distractors == 11


def test_shading_casts_shadows_and_occludes_ambient_light():
    """A point 10 mm behind a blocker (lights come from the camera's side) is darker than an open one."""
    from posekit.synth.lighting import shade

    plane = np.array([[-400, -400, 100], [400, -400, 100], [400, 400, 100], [-400, 400, 100]], np.float32)
    blocker = np.array([[-40, -40, 90], [40, -40, 90], [40, 40, 90], [-40, 40, 90]], np.float32)
    verts = np.concatenate([plane, blocker])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], np.int32)
    points = np.array([[0, 0, 100], [250, 0, 100]], np.float32)
    normals = np.array([[0, 0, -1], [0, 0, -1]], np.float32)
    albedo = np.full((2, 3), 0.5, np.float32)
    for seed in range(5):
        out = shade(albedo, points, normals, (verts, faces), np.random.default_rng(seed), 30.0)
        again = shade(albedo, points, normals, (verts, faces), np.random.default_rng(seed), 30.0)
        np.testing.assert_array_equal(out, again)
        assert (out[0].astype(int) < out[1]).all(), out


def test_shaded_crops_keep_the_objects_silhouette(tiny_root):
    ds = BopDataset(tiny_root)
    cam = ds.split("val").camera(*ds.split("val").image_keys()[0])[0]
    flat = render_crops(ds.models(), cam, ds.obj_ids[:1], 2, seed=4, realistic=False)
    lit = render_crops(ds.models(), cam, ds.obj_ids[:1], 2, seed=4, realistic=True)
    # The poses come first from the seed, so the silhouettes agree; only the colours change.
    assert [c.mask.shape for c in flat] == [c.mask.shape for c in lit]
    for a, b in zip(flat, lit):
        np.testing.assert_array_equal(a.mask, b.mask)
        assert not np.array_equal(a.rgb, b.rgb)


def test_pbr_repeats_give_train_pbr_its_share():
    from posekit.training.data import _pbr_repeats

    keys = [(0, 0), (0, 1), (1, 0)]
    assert _pbr_repeats(keys, 100, 0.0) == [("pbr", k) for k in keys]
    items = _pbr_repeats(keys, 90, 0.25)  # 90 cut-and-paste: 30 pbr make a quarter of 120
    assert len(items) == 30
    assert items[:3] == [("pbr", k) for k in keys]
    assert items[3:6] == [("pbr", (0, 0, 1)), ("pbr", (0, 1, 1)), ("pbr", (1, 0, 1))]
    assert items[-1] == ("pbr", (1, 0, 9))
    assert len(set(items)) == 30  # each repeat is its own item (its own randomisation)
    assert _pbr_repeats([], 90, 0.5) == []


def test_paste_scale_range_is_the_settings(tiny_root):
    """Placements scale each crop by (canvas width / crop source width) x a factor in [min, max]."""
    from posekit.training.config import TrainConfig
    from posekit.training.data import TrainingData

    ds = BopDataset(tiny_root)
    config = TrainConfig.preset("quick", "maskrcnn", input_size=(96, 64), images=20, crops="train_pbr",
                                paste_scale_min=0.4, paste_scale_max=0.6)
    gen = TrainingData(ds, config, ds.obj_ids).generator
    factors = np.array([p.scale * p.crop.source_width / 96 for i in range(30)
                        for p in gen.placements(np.random.default_rng(i))])
    assert len(factors) > 30 and factors.min() >= 0.4 - 1e-9 and factors.max() <= 0.6 + 1e-9
    assert factors.max() - factors.min() > 0.1  # spread over the range, not one value
    assert TrainConfig.preset("quick", "maskrcnn").digest() == TrainConfig.from_dict(
        {k: v for k, v in TrainConfig.preset("quick", "maskrcnn").to_dict().items()
         if not k.startswith("paste_scale")}).digest()
    with pytest.raises(TrainingError, match="paste_scale_min.*at most paste_scale_max"):
        TrainConfig.preset("quick", "maskrcnn", paste_scale_min=1.5, paste_scale_max=1.2)
