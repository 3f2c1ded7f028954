"""The networks: specs, ONNX export (backbones: test_backbones.py; each architecture: tests/plugins/detectors)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from posekit.errors import PluginError
from posekit.training.export import InferenceGraph, export_onnx
from posekit.training.models import ModelSpec, build_model
from posekit.training.runtime import paste_masks

SMALL = dict(backbone="tiny", input_size=(96, 64), fpn_channels=16, light_heads=True, box_batch=16, mask_batch=4,
             rpn_post_nms_train=50, rpn_post_nms_test=50)


def test_spec_validation_and_round_trip():
    spec = ModelSpec("retinamask", 3, levels=(3, 4, 5, 6, 7), **SMALL)
    assert ModelSpec.from_dict(spec.to_dict()) == spec
    assert spec.backbone_levels == (3, 4, 5) and len(spec.anchor_sizes) == 5
    with pytest.raises(PluginError, match="up to P6"):
        ModelSpec("maskrcnn", 3, levels=(5, 6, 7))
    with pytest.raises(PluginError, match="consecutive"):
        ModelSpec("maskrcnn", 3, levels=(2, 4))
    with pytest.raises(PluginError, match="backbone"):
        ModelSpec("maskrcnn", 3, backbone="vgg16")
    with pytest.raises(PluginError, match="box_head_norm"):
        ModelSpec("maskrcnn", 3, box_head_norm="batch")
    # A spec stored before box_head_norm existed is the plain box MLP it was trained with.
    old = {k: v for k, v in ModelSpec("maskrcnn", 3, box_head_norm="layer").to_dict().items() if k != "box_head_norm"}
    assert ModelSpec.from_dict(old).box_head_norm == "none"


def test_head_sizes_follow_light_heads_unless_given():
    def sizes(**kw):
        model = build_model(ModelSpec("maskrcnn", 3, levels=(2, 3), **{**SMALL, **kw}))
        heads = model.roi_heads
        return len(heads.mask_head), heads.box_head.fc6.out_features, heads.box_predictor.cls_score.in_features

    assert sizes() == (2, 128, 128)
    assert sizes(light_heads=False) == (4, 1024, 1024)
    assert sizes(mask_convs=4) == (4, 128, 128) and sizes(box_width=256) == (2, 256, 256)
    assert sizes(light_heads=False, mask_convs=3, box_width=64) == (3, 64, 64)
    with pytest.raises(PluginError, match="mask_convs"):
        ModelSpec("maskrcnn", 3, mask_convs=9)
    # A spec stored before the two existed builds the heads light_heads gave it.
    old = {k: v for k, v in ModelSpec("maskrcnn", 3, mask_convs=4).to_dict().items() if k not in ("mask_convs",
                                                                                                    "box_width")}
    assert ModelSpec.from_dict(old).mask_depth == 4 and ModelSpec.from_dict(old).box_units == 1024


def test_pool_levels_below_the_anchors():
    spec = ModelSpec("maskrcnn", 3, levels=(3, 4, 5, 6), pool_from=2, **SMALL)
    assert spec.pool_levels == (2, 3, 4, 5) and spec.backbone_levels == (3, 4, 5)
    assert spec.anchor_features == ("3", "4", "5", "p6")
    assert ModelSpec.from_dict(spec.to_dict()) == spec
    # A spec stored before pool_from existed pools from its lowest anchor level, as it was trained.
    old = {k: v for k, v in spec.to_dict().items() if k != "pool_from"}
    assert ModelSpec.from_dict(old).pool_levels == (3, 4, 5)
    with pytest.raises(PluginError, match="pool_from"):
        ModelSpec("maskrcnn", 3, levels=(3, 4), pool_from=4)
    with pytest.raises(PluginError, match="pool_from"):
        ModelSpec("retinamask", 3, levels=(3, 4), pool_from=1)
    for detector in ("maskrcnn", "retinamask"):
        model = build_model(ModelSpec(detector, 3, levels=(3, 4, 5, 6), pool_from=2, **SMALL))
        features = model.backbone(torch.zeros(1, 3, 64, 96))
        assert list(features) == ["2", "3", "4", "5", "p6"]  # P2 for RoIAlign only
        assert features["2"].shape[-2:] == (16, 24)
        pools = [model.roi_heads.box_roi_pool, model.roi_heads.mask_roi_pool] if detector == "maskrcnn" \
            else [model.mask_roi_pool]
        assert all(pool.featmap_names == ["2", "3", "4", "5"] for pool in pools)
        # Training runs: the anchor heads see 4 maps (one anchor set each), the RoI heads 4 body levels.
        model.train()
        target = {"boxes": torch.tensor([[10.0, 10.0, 30.0, 28.0]]), "labels": torch.tensor([1]),
                  "masks": torch.zeros(1, 64, 96, dtype=torch.uint8)}
        target["masks"][0, 10:28, 10:30] = 1
        losses = model([torch.rand(3, 64, 96)], [target])
        assert all(torch.isfinite(v) for v in losses.values())


def test_plan_pool_from_follows_torchvisions_level_rule():
    from posekit.training.anchors import plan_anchors

    # Objects of 38-160 px: anchors from P3 (log2(38 / 4) = 3.2); torchvision would pool a 38 px RoI from
    # floor(4 + log2(38 / 224)) = 1 -> P2, the finest level the network has.
    plan = plan_anchors(np.linspace(38, 160, 500), (2, 6))
    assert plan.levels[0] == 3 and plan.pool_from == 2 and plan.as_dict()["pool_from"] == 2
    # Objects of 16 px and up already have P2 anchors; objects of 120 px and up are pooled from P3 at least.
    assert plan_anchors(np.linspace(16, 80, 500), (2, 6)).pool_from == 0
    assert plan_anchors(np.linspace(130, 400, 500), (2, 6)).levels[0] == 5
    assert plan_anchors(np.linspace(130, 400, 500), (2, 6)).pool_from == 3
    assert plan_anchors(np.linspace(38, 160, 500), (3, 6)).pool_from == 0  # no P2 in the network


def test_paste_masks_matches_torchvision():
    from torchvision.models.detection.roi_heads import paste_masks_in_image

    rng = np.random.default_rng(0)
    masks = rng.random((6, 28, 28)).astype(np.float32)
    masks[:, 8:20, 8:20] += 0.6  # a blob in the middle
    boxes = np.array([[10, 5, 60, 40], [0, 0, 30, 30], [70, 50, 96, 64], [33.3, 12.7, 41.9, 20.2],
                      [-5, -5, 20, 20], [50, 10, 51, 11]], np.float32)
    ours = paste_masks(masks, boxes, 64, 96, 0.5)
    ref = paste_masks_in_image(torch.from_numpy(masks[:, None]), torch.from_numpy(boxes), (64, 96))[:, 0] > 0.5
    assert ours.shape == (6, 64, 96)
    agree = (ours == ref.numpy()).mean(axis=(1, 2))
    assert (agree > 0.998).all()
    assert paste_masks(np.zeros((0, 28, 28)), np.zeros((0, 4)), 5, 7).shape == (0, 5, 7)


def _with_confident_random_head(model, detector):
    """Random weights whose scores spread out (and exceed the floor), so outputs are comparable."""
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        if detector == "retinamask":
            head = model.head.classification_head.cls_logits
            head.weight.copy_(torch.randn(head.weight.shape, generator=gen) * 0.05)
            head.bias.zero_()
        else:
            pred = model.roi_heads.box_predictor.cls_score
            pred.weight.copy_(torch.randn(pred.weight.shape, generator=gen) * 0.5)


@pytest.mark.parametrize("detector,backbone,box_head_norm,pool_from", [
    ("maskrcnn", "tiny", "none", 0), ("retinamask", "tiny", "none", 0),
    ("maskrcnn", "efficientnet-lite0", "layer", 0), ("retinamask", "efficientnet-lite2", "none", 0),
    ("maskrcnn", "tiny", "layer", 2), ("retinamask", "tiny", "none", 2)])
def test_onnx_and_torch_graphs_agree(detector, backbone, box_head_norm, pool_from, tmp_path):
    import onnxruntime as ort

    torch.manual_seed(0)
    # ImageNet backbones: their pretrained weights, frozen BatchNorm and own input scaling.
    norm = "frozen_bn" if backbone != "tiny" else "gn"
    spec = ModelSpec(detector, 3, levels=(3, 4, 5), score_floor=0.0, max_detections=30, pool_from=pool_from,
                     **{**SMALL, "backbone": backbone, "norm": norm, "box_head_norm": box_head_norm})
    model = build_model(spec).eval()
    _with_confident_random_head(model, detector)
    path = export_onnx(model, spec, tmp_path / "m.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref = [t.numpy() for t in InferenceGraph(model, spec)(x)]
    out = session.run(None, {"image": x.numpy()})
    assert len(ref[0]) == 30 and len(out[0]) == 30
    order = np.argsort(-ref[2])[:20]  # the 20 best: away from the cut at 30
    np.testing.assert_array_equal(out[1][order], ref[1][order])
    np.testing.assert_allclose(out[2][order], ref[2][order], atol=1e-3)
    np.testing.assert_allclose(out[0][order], ref[0][order], atol=1.0)
    a = paste_masks(out[3][order, 0], out[0][order], 64, 96)
    b = paste_masks(ref[3][order, 0], ref[0][order], 64, 96)
    iou = (a & b).sum((1, 2)) / np.maximum((a | b).sum((1, 2)), 1)
    assert (iou[(a | b).any((1, 2))] > 0.95).all()
    # Zero detections (a blank graph output) also run.
    blank = session.run(None, {"image": np.zeros((1, 3, 64, 96), np.float32) - 100})
    assert blank[3].ndim == 4


@pytest.mark.parametrize("detector", ["maskrcnn", "retinamask"])
def test_deployed_graph_takes_one_roialign_sample_per_bin(detector, tmp_path):
    import onnx

    from posekit.training.export import INFERENCE_ROI_SAMPLING, roi_sampling_of
    from posekit.training.roi_pool import BagRoIAlign

    spec = ModelSpec(detector, 3, levels=(3, 4), **SMALL)
    ratios = {}
    for name, roi_sampling in (("deployed", INFERENCE_ROI_SAMPLING), ("training", None)):
        model = build_model(spec).eval()
        assert {m.sampling_ratio for m in model.modules() if isinstance(m, BagRoIAlign)} == {2}  # training's
        path = export_onnx(model, spec, tmp_path / f"{name}.onnx", roi_sampling=roi_sampling)
        nodes = [n for n in onnx.load(str(path)).graph.node if n.op_type == "RoiAlign"]
        assert nodes  # Mask R-CNN: box and mask pools; RetinaMask: the mask pool
        ratios[name] = {onnx.helper.get_attribute_value(a) for n in nodes for a in n.attribute
                        if a.name == "sampling_ratio"}
        assert roi_sampling_of(path) == ratios[name].copy().pop()
    assert INFERENCE_ROI_SAMPLING == 1 and ratios == {"deployed": {1}, "training": {2}}
    # The torch runtime's graph is the exported one: its pools sample as the ONNX file's.
    model = build_model(spec).eval()
    InferenceGraph(model, spec)
    assert {m.sampling_ratio for m in model.modules() if isinstance(m, BagRoIAlign)} == {1}


def test_auto_norm_follows_the_checkpoint(tmp_path):
    from posekit.training.config import TrainConfig
    from posekit.training.train import save_weights

    spec = ModelSpec("maskrcnn", 2, levels=(3, 4), norm="bn", box_head_norm="layer", **SMALL)
    save_weights(tmp_path / "weights.pt", build_model(spec), spec)
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, tmp_path / "resnet.pth")
    assert TrainConfig("maskrcnn", weights=str(tmp_path / "weights.pt")).resolved_norm == "bn"
    assert TrainConfig("maskrcnn", weights=str(tmp_path / "resnet.pth")).resolved_norm == "frozen_bn"
    assert TrainConfig("maskrcnn").resolved_norm == "gn"
    # The box MLP: normalised from scratch, the checkpoint's own from a posekit one, plain from another.
    assert TrainConfig("maskrcnn", weights=str(tmp_path / "weights.pt")).resolved_box_head_norm == "layer"
    assert TrainConfig("maskrcnn", weights=str(tmp_path / "resnet.pth")).resolved_box_head_norm == "none"
    assert TrainConfig("maskrcnn").resolved_box_head_norm == "layer"


def test_normalised_box_head_keeps_torchvisions_names_and_live_units(tmp_path):
    from posekit.training.backbones import load_pretrained

    a = build_model(ModelSpec("maskrcnn", 2, levels=(3, 4), **SMALL))
    b = build_model(ModelSpec("maskrcnn", 2, levels=(3, 4), box_head_norm="layer", **SMALL))
    # A torchvision (e.g. COCO) box MLP loads into the normalised one by name.
    torch.save(a.state_dict(), tmp_path / "plain.pt")
    load_pretrained(b, tmp_path / "plain.pt")
    plain, normed = a.roi_heads.box_head.state_dict(), b.roi_heads.box_head.state_dict()
    assert set(normed) - set(plain) == {"norm6.weight", "norm6.bias", "norm7.weight", "norm7.bias"}
    assert all(torch.equal(plain[k], normed[k]) for k in plain)
    # A first layer whose biases all went negative (what AdamW does to the plain MLP) leaves
    # no plain unit firing, and every RoI the same features; after LayerNorm each RoI still
    # has about half its units on.
    x = torch.rand(40, SMALL["fpn_channels"], 7, 7)
    with torch.no_grad():
        for model in (a, b):
            model.roi_heads.box_head.fc6.bias.fill_(-1e3)
        out = a.roi_heads.box_head(x)
        assert torch.equal(out, out[:1].expand_as(out))
        on = (b.roi_heads.box_head.norm6(b.roi_heads.box_head.fc6(x.flatten(1))) > 0).float().mean(1)
    assert ((on > 0.2) & (on < 0.8)).all()


@pytest.mark.parametrize("detector", ["maskrcnn", "retinamask"])
def test_backbone_body_trains_at_its_own_learning_rate(detector):
    from posekit.training.config import TrainConfig
    from posekit.training.train import param_groups

    spec = ModelSpec(detector, 3, levels=(3, 4, 5), **{**SMALL, "backbone": "efficientnet-lite0",
                                                        "norm": "frozen_bn"})
    model = build_model(spec)
    for p in model.backbone.body.parameters():  # a frozen body parameter belongs to no group
        p.requires_grad_(False)
        break
    config = TrainConfig.preset("quick", detector, backbone_lr=0.1)
    groups = param_groups(model, config)
    body = {id(p) for p in model.backbone.body.parameters() if p.requires_grad}
    rest = {id(p) for n, p in model.named_parameters() if p.requires_grad and not n.startswith("backbone.body.")}
    assert [g["lr_scale"] for g in groups] == [1.0, 0.1]
    assert {id(p) for p in groups[0]["params"]} == rest and {id(p) for p in groups[1]["params"]} == body
    assert body and rest  # both non-empty, and every trained parameter in exactly one group
    assert sum(len(g["params"]) for g in groups) == sum(p.requires_grad for p in model.parameters())
    # A network without a backbone.body, or the body at the full rate: one group, in the model's order.
    plain = torch.nn.Sequential(torch.nn.Linear(2, 2))
    assert [g["lr_scale"] for g in param_groups(plain, config)] == [1.0]
    one = param_groups(model, TrainConfig.preset("quick", detector))
    assert len(one) == 1 and one[0]["params"] == [p for p in model.parameters() if p.requires_grad]
