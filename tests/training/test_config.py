"""Training settings: presets, overrides, validation, digests, learning-rate schedule."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest

from posekit.errors import TrainingError
from posekit.training.config import TrainConfig, lr_at


def test_presets():
    quick = TrainConfig.preset("quick", "maskrcnn")
    assert (quick.setting, quick.backbone, quick.input_size, quick.images) == (
        "quick", "efficientnet-lite0", (320, 240), 300)
    assert quick.epochs == 7  # at 3 the val mAP was still rising steeply; 7 in bfloat16 steps take 6's time (config.py)
    # The per-object randomisation is off at the quick setting, the camera effects on; full keeps both.
    assert (quick.aug_light, quick.aug_material, quick.aug_edges, quick.aug_occluders) == (0, 0, 0, 0)
    assert (quick.aug_noise, quick.aug_exposure) == (0.5, 0.5)
    # bfloat16 steps where the CPU runs them natively at the quick setting; the full one stays float32.
    assert quick.precision == "auto" and TrainConfig.preset("full", "maskrcnn").precision == "fp32"
    assert (quick.light_heads, quick.mask_convs, quick.box_width) == (True, 4, 1024)  # light but for these two
    assert (quick.optimizer, quick.batch_size, quick.trainable_stages, quick.resolved_norm) == (
        "adamw", 2, 2, "frozen_bn")
    # Another backbone brings its own normalisation: tiny trains from scratch with BatchNorm.
    tiny = TrainConfig.preset("quick", "maskrcnn", backbone="tiny")
    assert (tiny.setting, tiny.norm, tiny.resolved_norm, tiny.trainable_stages) == ("custom", "bn", "bn", 5)
    assert TrainConfig.preset("quick", "maskrcnn", backbone="tiny", norm="gn").norm == "gn"
    full = TrainConfig.preset("full", "retinamask", "cutpaste+pbr")
    assert (full.backbone, full.input_size, full.images, full.max_objects) == (
        "efficientnet-lite0", (512, 384), 10000, 20)
    assert (full.optimizer, full.momentum, full.weight_decay, full.trainable_stages) == ("sgd", 0.9, 1e-5, 4)
    assert TrainConfig.preset("full", "maskrcnn", device="cuda").backbone == "efficientnet-lite2"
    assert (full.aug_light, full.aug_material, full.aug_edges, full.aug_occluders) == (0.5, 0.5, 0.5, 0.3)
    assert TrainConfig.preset("full", "maskrcnn", backbone="resnet18").resolved_norm == "gn"


def test_precision_auto_is_bf16_only_where_the_cpu_runs_it_natively(monkeypatch):
    import torch

    with pytest.raises(TrainingError, match=r"precision='fp16'.*auto, fp32, bf16"):
        TrainConfig("maskrcnn", precision="fp16")
    assert TrainConfig("maskrcnn").precision == "fp32"  # the dataclass default: what models stored before trained in
    assert TrainConfig("maskrcnn", precision="bf16").resolved_precision == "bf16"
    assert TrainConfig("maskrcnn", precision="fp32").resolved_precision == "fp32"
    assert TrainConfig("maskrcnn", precision="auto", device="cuda").resolved_precision == "fp32"
    for native, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda native=native: native)
        assert TrainConfig("maskrcnn", precision="auto").resolved_precision == expected
    # A model stored before the field existed trained in float32, and keeps its digest.
    quick = TrainConfig.preset("quick", "maskrcnn")
    old = {k: v for k, v in quick.to_dict().items() if k != "precision"}
    assert TrainConfig.from_dict(old).precision == "fp32"
    assert TrainConfig.from_dict(old).digest() == replace(quick, precision="fp32").digest()


def test_overrides_make_a_custom_setting():
    assert TrainConfig.preset("quick", "maskrcnn", lr=0.05).setting == "custom"
    assert TrainConfig.preset("quick", "maskrcnn", lr=1e-3).setting == "quick"
    assert TrainConfig.preset("quick", "maskrcnn", lr=None, threads=1).setting == "quick"
    assert TrainConfig.preset("quick", "maskrcnn", input_size=[320, 240]).setting == "quick"
    with pytest.raises(TrainingError, match="unknown training setting"):
        TrainConfig.preset("medium", "maskrcnn")


@pytest.mark.parametrize("field,value,match", [
    ("detector", "yolo", "maskrcnn, retinamask"), ("trainset", "pbr", "cutpaste"), ("images", 3, "at least 10"),
    ("max_objects", 0, "1 to 100"), ("lr", 0.0, "positive"), ("input_size", (16, 16), ">= 32"),
    ("backbone", "vgg", "resnet50"), ("crops", "web", "render"), ("box_head_norm", "batch", "auto, layer or none"),
])
def test_invalid_settings_name_the_setting(field, value, match):
    args = {"detector": "maskrcnn", field: value}
    with pytest.raises(TrainingError, match=match) as info:
        TrainConfig(**args)
    assert field in str(info.value)


def test_digest_and_round_trip():
    a = TrainConfig.preset("quick", "maskrcnn")
    assert a.digest() == TrainConfig.preset("quick", "maskrcnn", threads=1).digest()
    assert a.digest() != TrainConfig.preset("quick", "maskrcnn", lr=0.03).digest()
    # A field added later is left out of the digest at its old behaviour's value, in it otherwise.
    assert a.digest() == _digest_without(a, "backbone_lr", "objects", "aug_white_balance", *_CUTPASTE_LATER)
    assert a.digest() != TrainConfig.preset("quick", "maskrcnn", backbone_lr=0.5).digest()
    assert a.digest() != TrainConfig.preset("quick", "maskrcnn", objects="1").digest()
    assert TrainConfig.from_dict(a.to_dict()) == a
    assert a.resolved_norm == "frozen_bn" and TrainConfig.preset("full", "maskrcnn").resolved_norm == "frozen_bn"
    assert TrainConfig("maskrcnn", norm="bn", weights="x.pth").resolved_norm == "bn"


def test_settings_stored_before_a_field_existed_read_back_at_its_old_value():
    quick = TrainConfig.preset("quick", "maskrcnn")
    assert (quick.box_head_norm, quick.resolved_box_head_norm, quick.max_detections) == ("auto", "layer", 30)
    old = {k: v for k, v in quick.to_dict().items() if k not in ("box_head_norm", "max_detections")}
    back = TrainConfig.from_dict(old)
    assert (back.box_head_norm, back.resolved_box_head_norm, back.max_detections) == ("none", "none", 100)
    # So an older model (plain box MLP, 100 detections) is not taken for one of today's quick setting.
    assert back.digest() != quick.digest()
    assert back.digest() == replace(quick, box_head_norm="none", max_detections=100).digest()
    assert back.digest() == _digest_without(back, "box_head_norm", "max_detections", "backbone_lr", "objects",
                                           "aug_white_balance", *_CUTPASTE_LATER)
    # A model stored before the head sizes could be set keeps its digest: they were light_heads' then.
    old = {k: v for k, v in quick.to_dict().items() if k not in ("mask_convs", "box_width")}
    assert TrainConfig.from_dict(old).digest() == replace(quick, mask_convs=0, box_width=0).digest()


def test_learning_rate_schedule():
    cfg = TrainConfig("maskrcnn", lr=0.1, warmup_iters=10)
    assert lr_at(0, 100, cfg) == pytest.approx(0.001)
    assert lr_at(5, 100, cfg) == pytest.approx(0.1 * (0.01 + 0.99 * 0.5))
    assert lr_at(10, 100, cfg) == pytest.approx(0.1)
    assert lr_at(55, 100, cfg) == pytest.approx(0.1 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * 0.5))))
    assert lr_at(100, 100, cfg) == pytest.approx(0.001)
    # A warmup longer than a quarter of the run is shortened.
    assert lr_at(25, 100, TrainConfig("maskrcnn", lr=0.1, warmup_iters=1000)) == pytest.approx(0.1)


#: Cut-and-paste settings added on 2026-12-25 (second session), each at the fixed behaviour of before.
_CUTPASTE_LATER = ("distractor_kind", "distractors_per_image", "paste_scale_min", "paste_scale_max")


def _digest_without(config, *keys):
    import hashlib

    data = {k: v for k, v in config.to_dict().items() if k not in ("device", "threads", *keys)}
    return hashlib.sha1(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]
