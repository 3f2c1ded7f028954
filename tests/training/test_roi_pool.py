"""The training RoIAlign against torchvision's op: the same values and the same gradients."""
from __future__ import annotations

from collections import OrderedDict

import pytest
import torch
from torchvision.ops import MultiScaleRoIAlign, roi_align

from posekit.training.roi_pool import BagRoIAlign, merge_levels, roi_align_bag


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


def _levels_case():
    """Three FPN levels of three images (the third with no box), boxes on every level."""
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
    return gen, feats, boxes, [size] * 3


def test_multilevel_module_matches_torchvision_in_training_and_is_torchvision_in_eval():
    gen, feats, boxes, shapes = _levels_case()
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


def test_merge_levels_is_torchvision_multilevel_pool():
    _, feats, boxes, shapes = _levels_case()
    ref_pool = MultiScaleRoIAlign(list(feats), 7, 2)
    with torch.no_grad():
        ref = ref_pool(feats, boxes, shapes)
        rois = torch.cat([torch.cat([torch.full((len(b), 1), float(i)), b], 1) for i, b in enumerate(boxes)])
        levels = ref_pool.map_levels(boxes)
        ours = merge_levels(list(feats.values()), rois, levels, ref_pool.scales, (7, 7), 2)
    assert torch.equal(ours, ref)
    # A level with no RoI, and no RoI at all.
    with torch.no_grad():
        only = levels == 0
        assert torch.equal(merge_levels(list(feats.values()), rois[only], levels[only], ref_pool.scales, (7, 7), 2),
                           ref[only])
        assert merge_levels(list(feats.values()), rois[:0], levels[:0], ref_pool.scales, (7, 7), 2).shape == \
            (0, 8, 7, 7)


def test_exported_pool_gathers_instead_of_scattering(tmp_path):
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    _, feats, boxes, shapes = _levels_case()
    names = list(feats)

    class Pool(torch.nn.Module):  # one image's boxes as the graph input, as in a detector's export
        def __init__(self):
            super().__init__()
            self.pool = BagRoIAlign(names, 7, 2)

        def forward(self, f2, f3, f4, b):
            return self.pool(OrderedDict(zip(names, (f2, f3, f4))), [b], shapes[:1])

    pool = Pool().eval()
    args = tuple(v[:1].detach() for v in feats.values()) + (boxes[0],)
    path = tmp_path / "pool.onnx"
    torch.onnx.export(pool, args, str(path), dynamo=False, opset_version=17,
                      input_names=["f2", "f3", "f4", "b"], dynamic_axes={"b": {0: "n"}})
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert "RoiAlign" in ops and "ScatterElements" not in ops
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for b in (boxes[0], boxes[0][::3]):  # another box count than the traced one
        feed = {k: v.numpy() for k, v in zip(["f2", "f3", "f4"], args[:3])} | {"b": b.numpy()}
        with torch.no_grad():
            want = MultiScaleRoIAlign(names, 7, 2)(OrderedDict(zip(names, args[:3])), [b], shapes[:1])
        torch.testing.assert_close(torch.from_numpy(sess.run(None, feed)[0]), want, atol=1e-5, rtol=1e-5)
