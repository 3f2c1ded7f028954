"""Benchmarks of the learned detectors (``make bench``): inference per 640 x 480 image, training steps.

Networks are randomly initialised (timing does not depend on the weights, except
through the number of detections: with a score floor of 0 every image gives the
most detections a trained network keeps, ``train.max_detections`` (30), all pasted:
the worst case). Each detector with each backbone
(``tiny``, ``efficientnet-lite0`` with its ImageNet weights, frozen BatchNorm and the
preset's frozen stages, ``resnet18``) at the quick setting's size (320 x 240, light
heads) and the full setting's (512 x 384, full heads). ``POSEKIT_BENCH_THREADS`` sets
the threads (default 1).
"""
from __future__ import annotations

import os

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from posekit.training.store import write_meta  # noqa: E402

#: torch and ONNX Runtime threads. One by default: on a shared 2-core machine two OpenMP
#: threads spin-wait for each other and time several times slower, and less steadily.
THREADS = int(os.environ.get("POSEKIT_BENCH_THREADS", "1"))

SETTINGS = {
    "quick": dict(input_size=(320, 240), fpn_channels=64, light_heads=True, mask_convs=4, box_width=1024, box_batch=64,
                  mask_batch=16, rpn_post_nms_train=300, rpn_post_nms_test=300, levels=(2, 3, 4)),
    "full": dict(input_size=(512, 384), levels=(2, 3, 4, 5, 6)),
}
BACKBONES = ("tiny", "efficientnet-lite0", "resnet18")


def _backbone_args(backbone: str, setting: str) -> dict:
    """The backbone as the presets train it: frozen BatchNorm and frozen early stages for ImageNet bodies."""
    from posekit.training.config import TrainConfig

    preset = TrainConfig.preset(setting, "maskrcnn", backbone=backbone)
    return dict(backbone=backbone, norm=preset.resolved_norm,
                trainable_stages=preset.trainable_stages)


def _model_dir(tmp_path_factory, detector: str, setting: str, backbone: str):
    from posekit.training.export import export_onnx
    from posekit.training.models import ModelSpec, build_model
    from posekit.training.train import save_weights

    kw = dict(SETTINGS[setting], **_backbone_args(backbone, setting))
    if detector == "retinamask":
        kw["levels"] = tuple(lv for lv in kw["levels"] if lv >= 3) + ((7,) if setting == "full" else ())
    from posekit.training.config import TrainConfig

    spec = ModelSpec(detector, 8, score_floor=0.0, max_detections=TrainConfig("maskrcnn").max_detections, **kw)
    torch.manual_seed(0)
    model = build_model(spec).eval()
    folder = tmp_path_factory.mktemp(f"bench-{detector}-{setting}-{backbone}")
    save_weights(folder / "weights.pt", model, spec)
    export_onnx(model, spec, folder / "model.onnx")
    from posekit.training.quantize import quantize_heads

    w, h = spec.input_size
    rng = np.random.default_rng(0)  # timing only: noise calibrates the ranges well enough
    int8 = quantize_heads(folder / "model.onnx", folder / "model.int8.onnx",
                          [rng.random((1, 3, h, w), dtype=np.float32) for _ in range(4)])
    write_meta(folder, {"dataset": "bench", "detector": detector, "trainset": "cutpaste", "obj_ids": list(range(1, 9)),
                        "input_size": list(spec.input_size), "in_channels": 3, "spec": spec.to_dict(), "int8": int8})
    return folder, model, spec


@pytest.fixture(scope="module", params=[(d, s, b) for d in ("maskrcnn", "retinamask") for s in ("quick", "full")
                                        for b in BACKBONES], ids=lambda p: "-".join(p))
def bench_model(request, tmp_path_factory):
    return request.param, _model_dir(tmp_path_factory, *request.param)


@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)


@pytest.mark.parametrize("runtime", ["onnx", "onnx-int8", "torch"])
def test_inference_per_640x480_image(benchmark, bench_model, image, runtime):
    """``onnx-int8``: ONNX Runtime with the heads in 8-bit integers (``precision`` int8)."""
    from posekit.training.runtime import DetectorRuntime

    (detector, setting, backbone), (folder, _, _) = bench_model
    precision = "int8" if runtime == "onnx-int8" else "fp32"
    rt = DetectorRuntime(folder, runtime.split("-")[0], threads=THREADS, precision=precision)
    rt.detect(image, score_threshold=0.0)  # warm up
    benchmark.extra_info.update(detector=detector, setting=setting, backbone=backbone, runtime=runtime)
    dets = benchmark.pedantic(rt.detect, args=(image,), kwargs={"score_threshold": 0.0}, rounds=5, iterations=1)
    assert all(d.mask.shape == (480, 640) for d in dets)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_training_step_images_per_second(benchmark, bench_model, precision):
    """One SGD step of a batch of 4; ``bf16``: under torch's autocast, as ``train.precision`` bf16 trains."""
    from posekit.training.config import TrainConfig
    from posekit.training.cutpaste import CutPasteGenerator, Crop
    from posekit.training.train import step_loss, to_tensors

    if precision == "bf16" and TrainConfig("maskrcnn", precision="auto").resolved_precision != "bf16":
        pytest.skip("this CPU has no native bfloat16 (AVX512-BF16 or AMX): emulated, it would time slower than fp32")
    (detector, setting, backbone), (_, model, spec) = bench_model
    torch.set_num_threads(THREADS)
    w, h = spec.input_size
    crops = [Crop(o, np.full((40, 30, 3), 30 * o, np.uint8), np.ones((40, 30), bool), 640) for o in range(1, 9)]
    gen = CutPasteGenerator(crops, (w, h), 20, seed=0)
    batch = [to_tensors(gen(i), {o: o for o in range(1, 9)}, 3, "cpu") for i in range(4)]
    model.train()
    # Only what trains: frozen stages take no gradient, as in training.
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-3, momentum=0.9,
                          weight_decay=1e-5)

    def step():
        loss = step_loss(model, [b[0] for b in batch], [b[1] for b in batch], precision == "bf16")
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()  # warm up
    benchmark.extra_info.update(detector=detector, setting=setting, backbone=backbone, batch=len(batch),
                                precision=precision)
    benchmark.pedantic(step, rounds=3, iterations=1)
    model.eval()
    if benchmark.stats is not None:  # None with --benchmark-disable
        benchmark.extra_info["images_per_s"] = round(len(batch) / benchmark.stats.stats.mean, 3)


@pytest.mark.parametrize("pool", ["torchvision", "bag"])
@pytest.mark.parametrize("output_size,rois", [(7, 64), (14, 16)], ids=["box-7x7", "mask-14x14"])
def test_training_roi_align_forward_backward(benchmark, pool, output_size, rois):
    """RoIAlign forward and backward of one quick-setting training step (2 images at 320 x 240, FPN P2-P4 of 64
    channels): torchvision's op against posekit's training pool (:mod:`posekit.training.roi_pool`)."""
    from collections import OrderedDict

    from torchvision.ops import MultiScaleRoIAlign

    from posekit.training.roi_pool import BagRoIAlign

    torch.set_num_threads(THREADS)
    gen = torch.Generator().manual_seed(0)
    feats = OrderedDict((str(lv), torch.randn(2, 64, 240 // 2 ** lv, 320 // 2 ** lv, generator=gen, requires_grad=True))
                        for lv in (2, 3, 4))
    boxes = []
    for _ in range(2):
        xy = torch.rand(rois, 2, generator=gen) * torch.tensor([280.0, 200.0])
        boxes.append(torch.cat([xy, xy + torch.rand(rois, 2, generator=gen) * 120 + 8], 1))
    module = (MultiScaleRoIAlign if pool == "torchvision" else BagRoIAlign)(list(feats), output_size, 2).train()
    grad = torch.randn(2 * rois, 64, output_size, output_size, generator=gen)

    def step():
        out = module(feats, boxes, [(240, 320)] * 2)
        torch.autograd.grad(out, list(feats.values()), grad)

    step()
    benchmark.extra_info.update(pool=pool, rois=2 * rois, output_size=output_size)
    benchmark.pedantic(step, rounds=10, iterations=1)
