"""The training RoIAlign against torchvision's op: the same values and the same gradients."""
from __future__ import annotations

from collections import OrderedDict

import pytest
import torch
from torchvision.ops import MultiScaleRoIAlign, roi_align

from posekit.training.roi_pool import BagRoIAlign, roi_align_bag


def _rois(gen: torch.Generator, n: int, batch: int, width: float, height: float) -> torch.Tensor:
    """Random boxes, some partly or wholly outside the image, some thinner than a feature cell."""
    xy = torch.rand(n, 2, generator=gen) * torch.tensor([width * 1.2, height * 1.2]) - 12
    wh = torch.rand(n, 2, generator=gen) * torch.tensor([width / 2, height / 2]) + 0.2
    idx = torch.randint(0, batch, (n, 1), generator=gen).to(torch.float32)
    return torch.cat([idx, xy, xy + wh], 1)


@pytest.mark.parametrize("output_size,ratio", [((7, 7), 2), ((14, 14), 2), ((5, 3), 1), ((4, 4), 3)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_single_level_matches_torchvision(output_size, ratio, dtype):
    gen = torch.Generator().manual_seed(1)
    feat = torch.randn(2, 6, 13, 17, generator=gen, dtype=dtype, requires_grad=True)
    rois = _rois(gen, 40, 2, 17 * 4, 13 * 4).to(dtype)
    rois[0] = torch.tensor([1, -30, -30, -6, -6])      # wholly outside, more than a cell off: zeros
    rois[1] = torch.tensor([0, 60, 45, 80, 70])        # over the far border
    rois[2] = torch.tensor([1, 10, 10, 10.1, 10.1])    # a degenerate box (width clamped to one cell)
    ref = roi_align(feat, rois, output_size, 0.25, ratio)
    ours = roi_align_bag([feat], rois, torch.zeros(40, dtype=torch.long), [0.25], output_size, ratio)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(ours, ref, atol=tol, rtol=tol)
    assert ours[0].abs().max() == 0
    grad = torch.randn(ref.shape, generator=gen, dtype=dtype)
    (g_ref,) = torch.autograd.grad(ref, feat, grad)
    (g_ours,) = torch.autograd.grad(ours, feat, grad)
    torch.testing.assert_close(g_ours, g_ref, atol=tol * 10, rtol=tol)


def test_gradient_by_finite_differences():
    gen = torch.Generator().manual_seed(2)
    feat = torch.randn(1, 2, 6, 7, generator=gen, dtype=torch.float64, requires_grad=True)
    rois = _rois(gen, 5, 1, 7 * 2, 6 * 2).to(torch.float64)
    levels = torch.zeros(5, dtype=torch.long)
    assert torch.autograd.gradcheck(lambda f: roi_align_bag([f], rois, levels, [0.5], (3, 3), 2), (feat,))


def test_multilevel_module_matches_torchvision_in_training_and_is_torchvision_in_eval():
    gen = torch.Generator().manual_seed(3)
    size = (128, 160)  # image (h, w); levels at strides 4, 8, 16
    feats = OrderedDict((str(k), torch.randn(2, 8, size[0] // s, size[1] // s, generator=gen, requires_grad=True))
                        for k, s in ((2, 4), (3, 8), (4, 16)))
    boxes = []
    for _ in range(2):  # small boxes go to P2, large ones to P4
        xy = torch.rand(30, 2, generator=gen) * torch.tensor([140.0, 110.0])
        wh = torch.rand(30, 2, generator=gen) ** 2 * 150 + 4
        boxes.append(torch.cat([xy, xy + wh], 1))
    boxes[0][0] = torch.tensor([-20.0, -40.0, 230.0, 210.0])  # area over 224^2: P4
    boxes.append(torch.zeros(0, 4))  # a third image with no box
    feats = OrderedDict((k, torch.cat([v, v[:1]])) for k, v in feats.items())
    shapes = [size] * 3
    ref_pool = MultiScaleRoIAlign(list(feats), 7, 2)
    ours_pool = BagRoIAlign(list(feats), 7, 2)
    ours_pool.train()
    ref = ref_pool(feats, boxes, shapes)
    ours = ours_pool(feats, boxes, shapes)
    levels = ours_pool.map_levels(boxes)
    assert set(levels.tolist()) == {0, 1, 2}  # every level is exercised
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-5)
    grad = torch.randn(ref.shape, generator=gen)
    g_ref = torch.autograd.grad(ref, list(feats.values()), grad)
    g_ours = torch.autograd.grad(ours, list(feats.values()), grad)
    for a, b in zip(g_ours, g_ref):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-5)
    ours_pool.eval()
    with torch.no_grad():
        assert torch.equal(ours_pool(feats, boxes, shapes), ref_pool(feats, boxes, shapes))


def test_no_rois_and_bad_ratio():
    feat = torch.randn(1, 3, 4, 4, requires_grad=True)
    out = roi_align_bag([feat], torch.zeros(0, 5), torch.zeros(0, dtype=torch.long), [1.0], (2, 2), 2)
    assert out.shape == (0, 3, 2, 2)
    with pytest.raises(ValueError, match="sampling_ratio"):
        roi_align_bag([feat], torch.zeros(1, 5), torch.zeros(1, dtype=torch.long), [1.0], (2, 2), 0)
