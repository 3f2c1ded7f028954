"""Training a detector: SGD on cut-and-paste images, validation mAP every epoch, early stopping.

As in the paper: SGD with momentum 0.9 and L2 weight decay 1e-5. From scratch
(no pretrained weights here) the learning rate is higher than the paper's 1e-4:
a linear warmup to ``lr`` then cosine decay. Every epoch ends with the mask
mAP@0.5 on the fixed validation images; the best epoch's weights are kept, and
training stops after ``patience`` epochs without improvement. A checkpoint
(weights, optimiser, history) is written every epoch: running the same command
again resumes where it stopped. The result is a model folder (weights.pt,
model.onnx, meta.json) that is also copied into the model store.
"""
from __future__ import annotations

import datetime
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import TrainingError
from ..fileio import atomic_write
from ..manager import get_trainable
from ..threads import keep_freed_memory
from ..types import Detection, bbox_from_mask
from .anchors import box_sizes, plan_anchors
from .config import TrainConfig, lr_at
from .cutpaste import Sample
from .data import TrainingData, is_gray_dataset
from .backbones import load_pretrained
from .models import ModelSpec, architecture, build_model
from .store import ONNX_FILE, WEIGHTS_FILE, ModelStore, write_meta

__all__ = ["train_detector", "TrainResult", "prepare", "to_tensors", "evaluate_samples", "save_weights",
           "load_weights"]

CHECKPOINT_FILE = "checkpoint.pt"
_ANCHOR_SAMPLES = 60
_GRAD_CLIP = 10.0


@dataclass(frozen=True)
class TrainResult:
    """A finished training: the model folder and its metadata."""

    path: Path
    meta: dict[str, Any]


def prepare(dataset, config: TrainConfig) -> tuple[TrainingData, ModelSpec, dict]:
    """The data and the architecture of a training run (levels and anchors from the object sizes)."""
    if not dataset.obj_ids:
        raise TrainingError(f"{dataset.root}: models_info.json lists no objects")
    obj_ids = config.object_ids(dataset.obj_ids)
    data = TrainingData(dataset, config, obj_ids)
    picks = np.linspace(0, len(data.train_items) - 1, min(_ANCHOR_SAMPLES, len(data.train_items))).astype(int)
    sizes = np.concatenate([box_sizes(data.sample(data.train_items[i]).boxes()) for i in picks] or [np.zeros(0)])
    plan = plan_anchors(sizes, get_trainable(config.detector).trainable.levels)
    spec = ModelSpec(
        config.detector, len(obj_ids), backbone=config.backbone, in_channels=1 if is_gray_dataset(dataset) else 3,
        input_size=config.input_size, levels=plan.levels, anchor_sizes=plan.sizes, norm=config.resolved_norm,
        trainable_stages=config.trainable_stages,
        fpn_channels=config.fpn_channels, light_heads=config.light_heads, mask_convs=config.mask_convs,
        box_width=config.box_width,
        box_head_norm=config.resolved_box_head_norm, box_batch=config.box_batch,
        mask_batch=config.mask_batch, score_floor=config.score_floor, max_detections=config.max_detections,
        rpn_post_nms_train=config.rpn_post_nms_train, rpn_post_nms_test=config.rpn_post_nms_test,
        pool_from=plan.pool_from if architecture(config.detector).pools_below_anchors else 0,
    )
    return data, spec, plan.as_dict()


def to_tensors(sample: Sample, class_of: dict[int, int], in_channels: int, device: str) -> tuple[torch.Tensor, dict]:
    """A sample as torchvision wants it: (C, H, W) float image in [0, 1] and a target dict."""
    img = torch.from_numpy(np.ascontiguousarray(sample.image)).to(device).permute(2, 0, 1).float() / 255.0
    if in_channels == 1:
        img = img.mean(dim=0, keepdim=True)
    masks = torch.from_numpy(sample.masks.astype(np.uint8)).to(device)
    labels = torch.tensor([class_of[int(o)] for o in sample.obj_ids], dtype=torch.int64, device=device)
    boxes = torch.from_numpy(sample.boxes()).to(device) if len(labels) else torch.zeros((0, 4), device=device)
    return img, {"boxes": boxes, "labels": labels, "masks": masks}


def save_weights(path: Path, model: torch.nn.Module, spec: ModelSpec) -> None:
    """weights.pt: the spec and the CPU state dict (written atomically)."""
    state = {"spec": spec.to_dict(), "state_dict": {k: v.cpu() for k, v in model.state_dict().items()}}
    atomic_write(path, lambda fh: torch.save(state, fh), binary=True)


def load_weights(path: str | Path, device: str = "cpu") -> tuple[torch.nn.Module, ModelSpec]:
    """Rebuild a network from a posekit weights.pt (eval mode, on ``device``)."""
    path = Path(path)
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
        spec = ModelSpec.from_dict(raw["spec"])
    except (OSError, KeyError, RuntimeError, TypeError) as exc:
        raise TrainingError(f"{path}: not a posekit weights file ({type(exc).__name__}: {exc})") from None
    model = build_model(spec)
    model.load_state_dict(raw["state_dict"])
    return model.to(device).eval(), spec


@torch.no_grad()
def evaluate_samples(model: torch.nn.Module, spec: ModelSpec, samples: Sequence[Sample], obj_ids: Sequence[int],
                     device: str = "cpu", batch: int = 4):
    """Mask and box mAP@0.5 of ``model`` (eval mode) on samples at the input size."""
    from ..metrics.detection import detection_map

    was_training = model.training
    model.eval()
    gt, pred = [], []
    class_of = {o: k + 1 for k, o in enumerate(obj_ids)}
    for start in range(0, len(samples), batch):
        chunk = samples[start: start + batch]
        images = [to_tensors(s, class_of, spec.in_channels, device)[0] for s in chunk]
        for s, out in zip(chunk, model(images)):
            gt.append([(int(o), m) for o, m in zip(s.obj_ids, s.masks)])
            dets = []
            for box, label, score, prob in zip(out["boxes"], out["labels"], out["scores"], out["masks"]):
                mask = (prob[0] > 0.5).cpu().numpy()
                if mask.any():
                    dets.append(Detection(obj_ids[int(label) - 1], float(score), mask, bbox_from_mask(mask)))
            pred.append(dets)
    model.train(was_training)
    return detection_map(gt, pred)


class _LazySamples(Sequence):
    """The validation samples, generated when read (10,000-image runs would hold a GB otherwise)."""

    def __init__(self, data: TrainingData, items: Sequence) -> None:
        self.data, self.items = data, list(items)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self.data.sample(it) for it in self.items[index]]
        return self.data.sample(self.items[index])


class _Run:
    """State of one training run (what the checkpoint holds)."""

    def __init__(self) -> None:
        self.epoch, self.iteration, self.best, self.best_box, self.best_epoch = 0, 0, -1.0, -1.0, -1
        self.history: list[dict[str, Any]] = []
        self.train_seconds, self.images_seen, self.done = 0.0, 0, False

    def state(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def load(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


def param_groups(model, config: TrainConfig) -> list[dict[str, Any]]:
    """The trained parameters in two groups: the backbone's body at ``lr * backbone_lr``, the rest at ``lr``.

    The body is every parameter named ``backbone.body.*`` (torchvision's layout, which both
    built-in architectures follow); a third party's network without one trains as one group,
    and so does every network at ``backbone_lr`` 1 (as before the option existed, so that its
    checkpoints resume). Each group carries its ``lr_scale``, which the schedule multiplies in.
    """
    body, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (body if name.startswith("backbone.body.") and config.backbone_lr != 1.0 else rest).append(p)
    groups = [{"params": rest, "lr_scale": 1.0}, {"params": body, "lr_scale": float(config.backbone_lr)}]
    return [g for g in groups if g["params"]]


def _optimizer(params, config: TrainConfig) -> torch.optim.Optimizer:
    if config.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=config.lr, betas=(config.momentum, 0.999), weight_decay=config.weight_decay)
    return torch.optim.SGD(params, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay)


def _setup_torch(config: TrainConfig) -> None:
    if config.threads:
        torch.set_num_threads(config.threads)
    if not config.device.startswith("cuda"):
        keep_freed_memory()  # no page faults for each step's freshly freed feature maps
    if config.device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainingError("device cuda asked for, but torch finds no CUDA GPU; use --device cpu")


def _resume(out: Path, config: TrainConfig, model, optimizer, run: _Run, echo: Callable[[str], None],
            stop_after: int | None = None) -> None:
    path = out / CHECKPOINT_FILE
    if not path.is_file():
        return
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if ckpt.get("digest") != config.digest():
        echo(f"{path}: made with other settings; starting afresh")
        return
    if stop_after is not None and ckpt["run"]["epoch"] > stop_after:
        echo(f"{path}: {ckpt['run']['epoch']} epochs done, more than the {stop_after} asked for; starting afresh")
        return
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError:  # same settings, another network (e.g. levels chosen by an older posekit)
        echo(f"{path}: made for another network; starting afresh")
        return
    optimizer.load_state_dict(ckpt["optimizer"])
    run.load(ckpt["run"])
    echo(f"resuming from {path} after epoch {run.epoch}")


def _save_checkpoint(out: Path, config: TrainConfig, model, optimizer, run: _Run) -> None:
    state = {"digest": config.digest(), "model": model.state_dict(), "optimizer": optimizer.state_dict(),
             "run": run.state()}
    atomic_write(out / CHECKPOINT_FILE, lambda fh: torch.save(state, fh), binary=True)


def step_loss(model, images: list[torch.Tensor], targets: list[dict], bf16: bool) -> torch.Tensor:
    """One batch's summed training loss, in float32; ``bf16``: the forward pass under torch's bfloat16 autocast
    (``TrainConfig.precision``), the weights and the sum staying float32."""
    with torch.autocast(images[0].device.type, dtype=torch.bfloat16, enabled=bf16):
        losses = model(images, targets)
    return sum(v.float() for v in losses.values())


def _epoch(model, optimizer, data: TrainingData, spec: ModelSpec, config: TrainConfig, run: _Run,
           total_iters: int, progress: bool) -> float:
    """One pass over the training items; returns the mean loss."""
    from tqdm import tqdm

    class_of = {o: k + 1 for k, o in enumerate(data.obj_ids)}
    order = np.random.default_rng([config.seed, 104729, run.epoch]).permutation(len(data.train_items))
    n_iter = math.ceil(len(order) / config.batch_size)
    params = [p for p in model.parameters() if p.requires_grad]
    model.train()
    bf16 = config.resolved_precision == "bf16"
    losses, start = [], time.perf_counter()
    bar = tqdm(range(n_iter), desc=f"{config.detector} epoch {run.epoch + 1}/{config.epochs}", unit="it",
               disable=not progress, leave=False)
    for b in bar:
        items = [data.train_items[i] for i in order[b * config.batch_size: (b + 1) * config.batch_size]]
        batch = [to_tensors(data.training_sample(it, run.epoch), class_of, spec.in_channels, config.device)
                 for it in items]
        for group in optimizer.param_groups:
            group["lr"] = lr_at(run.iteration, total_iters, config) * group.get("lr_scale", 1.0)
        loss = step_loss(model, [b_[0] for b_ in batch], [b_[1] for b_ in batch], bf16)
        if not torch.isfinite(loss):
            raise TrainingError(f"training diverged at epoch {run.epoch + 1}, step {b} (loss {loss.item()}); "
                                f"lower the learning rate (--lr, now {config.lr})")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, _GRAD_CLIP)
        optimizer.step()
        run.iteration += 1
        run.images_seen += len(items)
        losses.append(loss.detach().item())
        bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
    bar.close()
    run.train_seconds += time.perf_counter() - start
    return float(np.mean(losses)) if losses else float("nan")


def _finish(out: Path, dataset, config: TrainConfig, spec: ModelSpec, anchors: dict, data: TrainingData,
            run: _Run, echo: Callable[[str], None] = print) -> dict[str, Any]:
    from .. import __version__
    from .export import export_onnx, roi_sampling_of

    onnx, weights = out / ONNX_FILE, out / WEIGHTS_FILE
    if not onnx.is_file() or onnx.stat().st_mtime < weights.stat().st_mtime:  # a resumed, finished run is exported
        model, _ = load_weights(weights)
        export_onnx(model, spec, onnx)
    int8 = _int8_heads(out, onnx, data, spec, echo)
    meta = {
        "dataset": dataset.name,
        "dataset_root": str(Path(dataset.root).resolve()),
        "detector": config.detector,
        "trainset": config.trainset,
        "setting": config.setting,
        "obj_ids": list(data.obj_ids),
        # the objects' identity: a model run on another dataset with the same ids is refused (learned.py)
        "diameters": {str(o): float(dataset.models_info[o]["diameter"]) for o in data.obj_ids
                      if "diameter" in dataset.models_info.get(o, {})},
        "input_size": list(spec.input_size),
        "in_channels": spec.in_channels,
        "backbone": spec.backbone,
        "anchors": anchors,
        "spec": spec.to_dict(),
        "val_map50": round(run.best, 6),
        "val_box_map50": round(run.best_box, 6),
        "best_epoch": run.best_epoch + 1,
        "epochs_run": run.epoch,
        "complete": bool(run.done),
        "history": run.history,
        "train_images": len(data.train_items),
        "val_images": len(data.val_items),
        "crops": data.n_crops,
        "train_seconds": round(run.train_seconds, 2),
        "train_images_per_s": round(run.images_seen / max(run.train_seconds, 1e-9), 3),
        "precision": config.resolved_precision,
        "pretrained": config.weights,
        "config": config.to_dict(),
        "posekit_version": __version__,
        "torch_version": torch.__version__,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "weights": WEIGHTS_FILE,
        "onnx": ONNX_FILE,
        "roi_sampling": roi_sampling_of(onnx),  # RoIAlign's points per bin and axis in the ONNX file (training: 2)
    }
    if int8:
        meta["int8"] = int8
    write_meta(out, meta)
    return meta


#: Training images whose outputs set the int8 heads' activation ranges.
CALIBRATION_IMAGES = 16
#: Held-out images the int8 heads are checked on against float32 (spread over the run's validation items).
INT8_CHECK_IMAGES = 64
#: The int8 heads are dropped when their held-out mask mAP@0.5 is lower than float32's by more than this.
INT8_TOLERANCE = 0.03


def _spread(items: list, count: int) -> list:
    """Up to ``count`` of ``items``, evenly spaced (all of them when there are no more)."""
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, min(count, len(items))).round().astype(int))]


def _int8_heads(out: Path, onnx: Path, data: TrainingData, spec: ModelSpec,
                echo: Callable[[str], None]) -> dict[str, Any] | None:
    """The int8-heads model next to ``onnx`` (:mod:`.quantize`): kept when made from this ``onnx``, else written.

    Calibrated on :data:`CALIBRATION_IMAGES` training images spread over the run's items (their
    plain samples, without the epoch's randomisation), then checked against float32 in ONNX
    Runtime on up to :data:`INT8_CHECK_IMAGES` of its validation images: more than
    :data:`INT8_TOLERANCE` lower in mask mAP@0.5 and they are dropped (meta.json says so and
    why; the float32 model runs). A failure leaves the float32 model alone.
    """
    from .quantize import held_out_map, int8_decided, quantize_heads
    from .runtime import preprocess
    from .store import INT8_FILE, load_meta

    try:
        old = load_meta(out)
    except Exception:  # noqa: BLE001 - a first export has no meta yet
        old = {}
    if int8_decided(out, old, ONNX_FILE):
        return old["int8"]
    inputs = (preprocess(data.sample(it).image, spec.input_size, spec.in_channels)
              for it in _spread(data.train_items, CALIBRATION_IMAGES))
    try:
        info = quantize_heads(onnx, out / INT8_FILE, inputs)
        samples = [data.sample(it) for it in _spread(data.val_items, INT8_CHECK_IMAGES)]
        fp32, int8 = (held_out_map(f, samples, spec.input_size, spec.in_channels, data.obj_ids)
                      for f in (onnx, out / INT8_FILE))
    except Exception as exc:  # noqa: BLE001 - an optional speed-up: the float32 model still runs
        (out / INT8_FILE).unlink(missing_ok=True)
        echo(f"int8 heads not written ({type(exc).__name__}: {exc}); the float32 model runs")
        return None
    info.update(checked_on=len(samples), val_map50_fp32=round(fp32, 4), val_map50=round(int8, 4))
    if int8 < fp32 - INT8_TOLERANCE:
        (out / INT8_FILE).unlink(missing_ok=True)
        why = (f"validation mask mAP@0.5 {int8:.3f} against {fp32:.3f} in float32 on {len(samples)} images, "
               f"more than {INT8_TOLERANCE} lower")
        echo(f"int8 heads dropped ({why}); the float32 model runs")
        return {**info, "file": None, "dropped": why}
    echo(f"int8 heads: {info['quantized_nodes']} operators in 8 bits, calibrated on {info['calibration_images']} "
         f"training images ({info['seconds']:.1f} s); validation mask mAP@0.5 {int8:.3f} (float32 {fp32:.3f}, "
         f"{len(samples)} images)")
    return info


def train_detector(dataset, config: TrainConfig, out: str | Path | None = None, *, store: ModelStore | None = None,
                   save_to_store: bool = True, resume: bool = True, progress: bool = True,
                   echo: Callable[[str], None] = print, stop_after: int | None = None) -> TrainResult:
    """Train ``config.detector`` on ``dataset`` and write a model folder.

    Args:
        dataset: a BopDataset (or its root folder).
        config: the training settings (see :meth:`TrainConfig.preset`).
        out: the model folder; default the model store's entry for (dataset, detector, trainset).
        store: the model store (default: ``$POSEKIT_STORE`` or ``~/.cache/posekit/models``).
        save_to_store: also copy the result into the store when ``out`` is elsewhere.
        resume: continue from ``out``'s checkpoint when it was made with the same settings.
        progress: show progress bars.
        echo: where to print one-line progress messages.
        stop_after: stop after this many epochs of ``config``'s schedule (the learning
            rate still decays over ``config.epochs``); the folder then holds a usable but
            partial model (``meta["complete"]`` False) whose checkpoint a later call
            without ``stop_after`` trains on to the end. Selection races candidates so.
    """
    from ..datasets import BopDataset

    dataset = dataset if isinstance(dataset, BopDataset) else BopDataset(dataset)
    store = store or ModelStore()
    out = Path(out) if out else store.entry_dir(dataset.name, config.detector, config.trainset)
    out.mkdir(parents=True, exist_ok=True)
    _setup_torch(config)
    torch.manual_seed(config.seed)
    data, spec, anchors = prepare(dataset, config)
    pooled = f" (RoIs pooled from P{spec.pool_from})" if spec.pool_only_levels else ""
    echo(f"{config.detector} on {dataset.name} ({config.trainset}, {config.setting}): {len(data.train_items)} "
         f"training / {len(data.val_items)} validation images, {data.n_crops} crops, levels P{spec.levels[0]}-"
         f"P{spec.levels[-1]}{pooled}, {spec.backbone} at {spec.input_size[0]}x{spec.input_size[1]}"
         f"{', bfloat16 steps' if config.resolved_precision == 'bf16' else ''}")
    model = build_model(spec)
    if config.weights:
        loaded, total = load_pretrained(model, config.weights)
        echo(f"initialised {loaded}/{total} tensors from {config.weights}")
    model.to(config.device)
    optimizer = _optimizer(param_groups(model, config), config)
    run = _Run()
    if resume:
        _resume(out, config, model, optimizer, run, echo, stop_after)
    total_iters = config.epochs * math.ceil(len(data.train_items) / config.batch_size)
    val_samples = _LazySamples(data, data.val_items)
    last = config.epochs if stop_after is None else max(1, min(int(stop_after), config.epochs))
    while not run.done and run.epoch < last:
        loss = _epoch(model, optimizer, data, spec, config, run, total_iters, progress)
        scores = evaluate_samples(model, spec, val_samples, data.obj_ids, config.device)
        run.history.append({"epoch": run.epoch + 1, "loss": round(loss, 5), "val_map50": round(scores.mask_map50, 5),
                            "val_box_map50": round(scores.box_map50, 5), "train_seconds": round(run.train_seconds, 2)})
        if scores.mask_map50 > run.best:
            run.best, run.best_box, run.best_epoch = scores.mask_map50, scores.box_map50, run.epoch
            save_weights(out / WEIGHTS_FILE, model, spec)
        echo(f"epoch {run.epoch + 1}: loss {loss:.3f}, val mask mAP@0.5 {scores.mask_map50:.3f}, "
             f"box {scores.box_map50:.3f} (best {run.best:.3f}, epoch {run.best_epoch + 1})")
        run.epoch += 1
        run.done = run.epoch - 1 - run.best_epoch >= config.patience
        _save_checkpoint(out, config, model, optimizer, run)
    if run.epoch >= config.epochs:
        run.done = True
    _save_checkpoint(out, config, model, optimizer, run)
    meta = _finish(out, dataset, config, spec, anchors, data, run, echo)
    if save_to_store:
        store.save(out)
    return TrainResult(out, meta)
