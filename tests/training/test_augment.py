"""Domain randomisation: probabilities, determinism, what each effect changes and what it keeps."""
from __future__ import annotations

import numpy as np
import pytest

from posekit.training.augment import Randomisation, Randomiser
from posekit.training.config import TrainConfig
from posekit.training.cutpaste import BackgroundSource, Crop, CutPasteGenerator, Placement, compose

W, H = 96, 64


def _square(obj_id: int, size: int, colour) -> Crop:
    return Crop(obj_id, np.full((size, size, 3), colour, np.uint8), np.ones((size, size), bool), W)


def _textured(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    board = ((u // 4 + v // 4) % 2 * 160 + 40).astype(np.uint8)
    return np.clip(board[..., None] + rng.integers(0, 30, (H, W, 3)), 0, 255).astype(np.uint8)


def test_probabilities_come_from_the_config_and_are_checked():
    r = Randomisation.from_config(TrainConfig("maskrcnn", aug_blur=1.0, aug_light=0.0, aug_occluders=0.25))
    assert r.blur == 1.0 and r.light == 0.0 and r.occluders == 0.25 and r.per_image and r.per_object
    off = Randomisation()
    assert not off.per_image and not off.per_object
    with pytest.raises(ValueError, match="jpeg=1.5 is not a probability"):
        Randomisation(jpeg=1.5)


def test_switched_off_is_the_identity():
    img = _textured()
    rz = Randomiser(Randomisation())
    rng = np.random.default_rng(0)
    assert rz.image(img, rng) is img and rz.crop(img, rng) is img
    assert rz.edge_sigma(rng) == 0.0 and rz.occluder_count(rng) == 0


@pytest.mark.parametrize("name", ["exposure", "hsv", "blur", "motion_blur", "noise", "jpeg", "white_balance"])
def test_each_camera_effect_is_seeded_and_changes_the_image(name):
    img = _textured()
    rz = Randomiser(Randomisation(**{name: 1.0}))
    a = rz.image(img, np.random.default_rng(5))
    b = rz.image(img, np.random.default_rng(5))
    c = rz.image(img, np.random.default_rng(6))
    assert a.shape == img.shape and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, img) and not np.array_equal(a, c)


def test_white_balance_tints_gray():
    gray = np.full((H, W, 3), 128, np.uint8)
    tints = [Randomiser(Randomisation(white_balance=1.0)).image(gray, np.random.default_rng(s)) for s in range(6)]
    for tinted in tints:
        channels = tinted.reshape(-1, 3).astype(float)
        assert channels.std(axis=0).max() < 1.0  # one colour over the whole image: the camera's cast
        assert np.ptp(channels.mean(axis=0)) > 5  # a gray surface is no longer gray
    assert len({tuple(t[0, 0]) for t in tints}) == len(tints)


def test_blur_and_jpeg_do_what_they_say():
    img = _textured()
    blurred = Randomiser(Randomisation(blur=1.0)).image(img, np.random.default_rng(1))
    # A 4-px checkerboard loses contrast under a Gaussian blur, the mean stays.
    assert blurred.astype(float).std() < 0.97 * img.astype(float).std()
    assert abs(blurred.mean() - img.mean()) < 1.0
    jpeg = Randomiser(Randomisation(jpeg=1.0)).image(img, np.random.default_rng(1))
    err = np.abs(jpeg.astype(float) - img).mean()
    assert 0.5 < err < 25  # lossy, but the same picture


def test_crop_lighting_changes_colours_only():
    crop = np.full((20, 30, 3), (120, 90, 60), np.uint8)
    rz = Randomiser(Randomisation(light=1.0, material=1.0))
    out = rz.crop(crop, np.random.default_rng(3))
    assert out.shape == crop.shape and not np.array_equal(out, crop)
    np.testing.assert_array_equal(out, rz.crop(crop, np.random.default_rng(3)))
    assert crop[0, 0].tolist() == [120, 90, 60]  # the input is kept


def test_occluder_hides_what_it_covers_and_is_unlabelled():
    bg = np.zeros((H, W, 3), np.uint8)
    target = Placement(_square(1, 10, (255, 0, 0)), (30.5, 30.5), 1.0, 0.0)
    occluder = Placement(_square(-1, 4, (0, 255, 0)), (30.5, 30.5), 1.0, 0.0, label=False)
    s = compose(bg, [target, occluder])
    assert s.obj_ids.tolist() == [1]
    assert (s.instance_map == 0).sum() == 100 - 16  # the 4x4 occluder leaves 84 of the 100 pixels
    assert ((s.instance_map == -1) & (s.image[..., 1] == 255)).sum() == 16
    # An object left with under a quarter visible is dropped from the labels.
    big = Placement(_square(-1, 10, (0, 255, 0)), (30.5, 30.5), 1.0, 0.0, label=False)
    assert compose(bg, [target, big]).obj_ids.tolist() == []


def test_soft_edges_keep_the_sharp_mask():
    bg = np.zeros((H, W, 3), np.uint8)
    sharp = compose(bg, [Placement(_square(1, 20, (200, 200, 200)), (40.5, 30.5), 1.0, 0.0)])
    soft = compose(bg, [Placement(_square(1, 20, (200, 200, 200)), (40.5, 30.5), 1.0, 0.0, edge_sigma=1.0)])
    np.testing.assert_array_equal(sharp.instance_map, soft.instance_map)
    ys, xs = np.nonzero(sharp.instance_map == 0)
    assert soft.image[ys.mean().astype(int), xs.mean().astype(int), 0] == 200  # the middle is untouched
    edge = soft.image[ys.min(), xs.min() + 5, 0], soft.image[ys.min() - 1, xs.min() + 5, 0]
    assert 0 < edge[1] < edge[0] < 200  # inside and outside the boundary: mixed, the inside brighter


def test_generator_randomises_the_look_not_the_layout():
    crops = [_square(1, 12, (255, 0, 0)), _square(2, 10, (0, 0, 255))]
    gen = CutPasteGenerator(crops, (W, H), max_objects=4, seed=3, backgrounds=BackgroundSource())
    rz = Randomiser(Randomisation(light=1.0, material=1.0, exposure=1.0, noise=1.0, jpeg=1.0))
    clean = gen(7)
    a, b, c = gen(7, rz, 0), gen(7, rz, 0), gen(7, rz, 1)
    np.testing.assert_array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image) and not np.array_equal(a.image, clean.image)
    for s in (a, c):
        np.testing.assert_array_equal(s.instance_map, clean.instance_map)
        np.testing.assert_array_equal(s.obj_ids, clean.obj_ids)
    # Validation images (no randomiser) are what they were before randomisation existed.
    np.testing.assert_array_equal(gen(7).image, clean.image)
