"""Backbones: the record table, the FPN levels, input normalisation, pretrained loading."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from posekit.errors import PluginError
from posekit.training import config
from posekit.training.backbones import BACKBONES, build_backbone, get_backbone, load_pretrained, transform_args
from posekit.training.models import ModelSpec, build_model

SMALL = dict(backbone="tiny", input_size=(96, 64), fpn_channels=16, light_heads=True, box_batch=16, mask_batch=4,
             rpn_post_nms_train=50, rpn_post_nms_test=50)


def test_config_names_the_same_backbones():
    assert tuple(BACKBONES) == config.BACKBONES
    with pytest.raises(PluginError, match="unknown backbone 'vgg16'; use one of tiny"):
        get_backbone("vgg16")


def test_transform_uses_the_backbones_normalisation():
    spec = ModelSpec("maskrcnn", 2, backbone="resnet18", input_size=(96, 64))
    args = transform_args(spec)
    assert args["min_size"] == 64 and args["max_size"] == 96
    assert args["image_mean"] == list(BACKBONES["resnet18"].image_mean)
    gray = transform_args(ModelSpec("maskrcnn", 2, backbone="resnet18", in_channels=1))
    assert gray["image_mean"] == [pytest.approx((0.485 + 0.456 + 0.406) / 3)]
    assert build_model(spec).transform.image_std == list(BACKBONES["resnet18"].image_std)


@pytest.mark.parametrize("detector,levels,names", [
    ("maskrcnn", (3, 4, 5, 6), ["3", "4", "5", "p6"]),
    ("retinamask", (2, 3, 4, 5, 6, 7), ["2", "3", "4", "5", "p6", "p7"]),
    ("maskrcnn", (2, 3), ["2", "3"]),
])
def test_backbone_has_exactly_the_planned_levels(detector, levels, names):
    spec = ModelSpec(detector, 2, levels=levels, **SMALL)
    feats = build_backbone(spec).eval()(torch.zeros(1, 3, 64, 96))
    assert list(feats) == names
    for lv, f in zip(levels, feats.values()):
        assert f.shape[1] == 16 and f.shape[-1] == int(np.ceil(96 / 2**lv))


def test_gray_network_and_pretrained_resnet(tmp_path):
    import torchvision

    state = torchvision.models.resnet18(weights=None).state_dict()
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    spec = ModelSpec("maskrcnn", 2, backbone="resnet18", in_channels=1, norm="frozen_bn", input_size=(96, 64),
                     levels=(3, 4, 5))
    model = build_model(spec)
    loaded, total = load_pretrained(model, path)
    body = model.backbone.body.state_dict()
    # Every tensor of conv1..layer4 (not fc: the detector body stops after layer4).
    assert loaded == len([k for k in state if not k.startswith("fc.") and k in body])
    np.testing.assert_allclose(body["conv1.weight"].numpy(), state["conv1.weight"].sum(1, keepdim=True).numpy(),
                               rtol=1e-6)
    assert torch.equal(body["layer2.0.conv1.weight"], state["layer2.0.conv1.weight"])
    torch.save({"nothing": torch.zeros(3)}, tmp_path / "bad.pth")
    with pytest.raises(PluginError, match="no tensor matches"):
        load_pretrained(model, tmp_path / "bad.pth")
    with pytest.raises(PluginError, match="not found"):
        load_pretrained(model, tmp_path / "missing.pth")
