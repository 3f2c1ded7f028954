"""FPN levels and anchors chosen from the instance sizes."""
from __future__ import annotations

import numpy as np
import pytest

from posekit.training.anchors import box_sizes, plan_anchors

MASKRCNN, RETINAMASK = (2, 6), (2, 7)  # the level ranges their records declare


def test_box_sizes():
    np.testing.assert_allclose(box_sizes(np.array([[0, 0, 4, 9], [10, 10, 12, 10]])), [6.0, 0.0])


def test_levels_cover_the_size_range():
    sizes = np.linspace(30, 150, 1001)
    plan = plan_anchors(sizes, MASKRCNN)
    # p2 = 32.4 px: P3, whose smallest anchor is 32 px; p98 = 147.6 px needs a largest anchor >= 147.6:
    # P4's is 4 * 16 * 2^(2/3) = 101.6, P5's 203.2 -> P5.
    assert plan.levels == (3, 4, 5)
    np.testing.assert_allclose(plan.sizes[0], [32.0, 32 * 2 ** (1 / 3), 32 * 2 ** (2 / 3)], rtol=1e-4)
    np.testing.assert_allclose(plan.sizes[-1][0], 128.0)
    assert plan.size_range == pytest.approx((32.4, 147.6), abs=0.01)


def test_lowest_level_holds_the_nearest_anchor():
    # p2 = 22.63 px (lmo-like's crops at 400 x 300): P2's largest anchor, 4 * 4 * 2^(2/3) = 25.4 px, overlaps
    # it by IoU (22.63 / 25.4)^2 = 0.79; P3's smallest, 32 px, by (22.63 / 32)^2 = 0.50, under the RPN's 0.7.
    sizes = np.concatenate([np.full(3, 22.63), np.linspace(22.63, 98.4, 97)])
    plan = plan_anchors(sizes, MASKRCNN)
    assert plan.levels == (2, 3, 4)
    # The boundary between P2 and P3 is 16 * 2^(5/6) = 28.51 px, between 25.4 and 32 in scale.
    boundary = 16 * 2 ** (5 / 6)
    assert boundary == pytest.approx(np.sqrt(16 * 2 ** (2 / 3) * 32))
    assert plan_anchors(np.full(100, boundary * 0.99), MASKRCNN).levels[0] == 2
    assert plan_anchors(np.full(100, boundary * 1.01), MASKRCNN).levels[0] == 3
    assert plan_anchors(np.full(100, 30.3), MASKRCNN).levels[0] == 3  # lmo-like at 512 x 384: 32 px, IoU 0.90


def test_levels_clamped_to_the_architecture_range():
    assert plan_anchors(np.full(10, 3.0), MASKRCNN).levels == (2,)
    assert plan_anchors(np.linspace(700, 900, 10), MASKRCNN).levels == (5, 6)
    assert plan_anchors(np.linspace(700, 900, 10), RETINAMASK).levels == (5, 6, 7)


def test_no_sizes_gives_the_default_range():
    assert plan_anchors(np.zeros(0), RETINAMASK).levels == (3, 4, 5, 6)
    assert plan_anchors(np.zeros(0), RETINAMASK).as_dict()["aspect_ratios"] == [0.5, 1.0, 2.0]


def test_level_range_from_the_records():
    from posekit.manager import get_trainable

    assert get_trainable("maskrcnn").trainable.levels == MASKRCNN
    assert get_trainable("retinamask").trainable.levels == RETINAMASK
    # A range without P2 (an architecture whose body starts at stride 8) lifts tiny objects to P3,
    # and a range ending below P5 keeps the lowest level inside it.
    assert plan_anchors(np.full(10, 3.0), (3, 6)).levels == (3,)
    assert plan_anchors(np.linspace(700, 900, 10), (2, 4)).levels == (4,)
