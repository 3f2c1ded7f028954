"""A tiny dataset and tiny trained detectors, made once per test session (cached here)."""
from __future__ import annotations

import contextlib
import functools
from pathlib import Path

from posekit.training.config import TrainConfig

from .scenes import make_dataset


def tiny_config(detector: str, **overrides) -> TrainConfig:
    """A training run of a few seconds: 128 x 96 input, 16 images, one epoch."""
    args = dict(trainset="cutpaste", backbone="tiny", input_size=(128, 96), images=16, epochs=1, patience=1, batch_size=4,
                lr=0.01, warmup_iters=2, fpn_channels=32, light_heads=True, box_batch=32, mask_batch=8,
                rpn_post_nms_train=100, rpn_post_nms_test=100, crops_per_object=4, crops="train_pbr",
                max_objects=4, threads=1, scene_backgrounds=3, distractors=3,
                score_floor=0.0)  # a one-epoch RetinaNet scores about 0.01: keep its detections to check
    args.update(overrides)
    return TrainConfig(detector, setting="custom", **args)


@functools.cache
def tiny_dataset(base: Path) -> Path:
    """Two boxes, 128 x 96 images: 6 train_pbr, 3 val, 3 test (one scene each)."""
    return make_dataset(base / "tiny", n_objects=2, width=128, height=96, per_image=2, distance_mm=350.0)


@functools.cache
def trained_model(base: Path, detector: str) -> Path:
    """A detector folder (weights.pt, model.onnx, meta.json) trained for one epoch on :func:`tiny_dataset`."""
    from posekit.training.store import ModelStore
    from posekit.training.train import train_detector

    out = base / f"model-{detector}"
    with keeping_int8():
        train_detector(tiny_dataset(base), tiny_config(detector), out, store=ModelStore(base / "store"),
                       progress=False, echo=lambda *_: None)
    return out


@contextlib.contextmanager
def keeping_int8():
    """Inside: a training keeps its int8 heads whatever their held-out mAP.

    After one short epoch the held-out mask mAP@0.5 is noise (0.066 in float32 against 0.007
    with int8 heads on one host, within 0.03 on another), so the drop check would decide by
    chance whether the int8 path is tested at all; tests/training/test_quantize.py tests the drop.
    """
    import pytest

    from posekit.training import train

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train, "INT8_TOLERANCE", 1.0)
        yield
