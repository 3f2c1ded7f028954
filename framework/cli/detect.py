"""``posekit detect``: run a detector alone and write BOP default-detection JSON."""
from __future__ import annotations

import time
from pathlib import Path

import click

from ._common import (dataset_option, device_option, limit_option, out_option, param_option, parse_params,
                      plural, posekit_command, progress, quiet_option, split_option, store_option)

_EXAMPLES = [
    "posekit detect --dataset data/lmo-like --split val --detector maskrcnn --out dets.json",
    "posekit detect --dataset data/lmo-like --detector retinamask --model models/lmo-rm --out dets.json "
    "--param detector.score_threshold=0.1",
    "posekit detect --dataset data/lmo-like --detector oracle --out gt-dets.json --all-images",
]


def _has_gt(split, keys) -> bool:
    return any(split.gt(*k) for k in keys)


@posekit_command("detect", examples=_EXAMPLES, env=["POSEKIT_STORE", "POSEKIT_DISABLE_PLUGIN_AUTOLOAD"])
@dataset_option()
@split_option()
@click.option("--detector", required=True, metavar="NAME",
              help="Detector plugin: maskrcnn, retinamask, oracle, precomputed or an installed third party's.")
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True, path_type=Path), metavar="DIR",
              show_default="the model store's entry",
              help="A trainable detector's model folder (from `train-detector --out-dir`).")
@click.option("--trainset", default="", show_default="the best by validation mAP",
              help="A trainable detector with no --model: the store entry's training set.")
@store_option()
@click.option("--runtime", type=click.Choice(("onnx", "torch")), default=None, show_default="onnx",
              help="A trainable detector's inference runtime.")
@device_option(default=None, show_default="the plugin's (cpu)", help="Torch device of the detector.")
@click.option("--score-threshold", type=click.FloatRange(0, 1), default=None, show_default="the plugin's",
              help="Drop detections scoring lower.")
@param_option(kinds=("detector",))
@out_option(required=True, help="Detections JSON to write (BOP's default-detections format, COCO RLE masks).")
@limit_option()
@click.option("--all-images", is_flag=True, help="Every image of the split, not only those with targets.")
@quiet_option()
def command(dataset: Path, split: str, detector: str, model_dir: Path | None, trainset: str, store: Path | None,
            runtime: str | None, device: str | None, score_threshold: float | None, params: tuple[str, ...],
            out: Path, limit: int | None, all_images: bool, quiet: bool) -> None:
    """Detect objects in a split's images; print mask and box mAP@0.5 when the split has GT.

    Any installed detector runs; a trainable one (maskrcnn, retinamask, a third
    party's) loads its model folder (--model) or the model store's entry for the
    dataset.
    """
    from ..datasets import BopDataset
    from ..detections_io import write_detections
    from ..manager import get_plugin, get_record
    from ._common import check_out_file

    check_out_file(out, "detections file")
    data = BopDataset(dataset)
    bop_split = data.split(split)
    options = parse_params(params, kinds=("detector",))["detector"]
    record = get_record("detector", detector)
    named = {"model": str(model_dir) if model_dir else None, "runtime": runtime, "device": device,
             "score_threshold": score_threshold}
    if record.trainable is not None:
        named.update(trainset=trainset or None, store=str(store) if store else None)
    for key, value in named.items():
        if value is None:
            continue
        if key not in record.defaults:
            flag = "--" + key.replace("_", "-")
            raise click.UsageError(f"detector {detector!r} has no parameter {key!r} (given as {flag})")
        options[key] = value
    plugin = get_plugin("detector", detector, **options)
    plugin.setup(bop_split)
    keys = bop_split.image_keys() if all_images else bop_split.target_keys()
    keys = keys[:limit] if limit else keys
    no_depth = bop_split.scenes_without_depth(keys)
    if no_depth:
        click.echo(f"note: {plural(len(no_depth), 'scene')} of {split} {'has' if len(no_depth) == 1 else 'have'} "
                   "no depth/ folder: the detector sees the colour images, with no depth", err=True)
    dets, times = {}, {}
    for frame in progress(bop_split.frames(keys, depth_optional=True), quiet=quiet, total=len(keys),
                          desc=f"{detector} on {split}", unit="img"):
        start = time.perf_counter()
        dets[frame.key] = plugin.detect(frame)
        times[frame.key] = time.perf_counter() - start
    write_detections(out, dets, times)
    n = sum(len(v) for v in dets.values())
    mean_t = sum(times.values()) / max(len(times), 1)
    precision = getattr(plugin, "precision", None)  # a learned detector's: "fp32" or "int8" (its heads)
    how = f", {'int8 heads' if precision == 'int8' else 'float32'}" if precision else ""
    click.echo(f"{plural(n, 'detection')} in {plural(len(keys), 'image')} ({mean_t:.3f} s per image{how}) -> {out}")
    if keys and _has_gt(bop_split, keys):
        from ..metrics.detection import split_detection_map

        # a detector trained for some of the objects (train.objects) is scored on those
        scores = split_detection_map(bop_split, dets, obj_ids=getattr(plugin, "obj_ids", None))
        click.echo(f"mask mAP@0.5 {scores.mask_map50:.4f}, box mAP@0.5 {scores.box_map50:.4f} "
                   f"({scores.n_gt} GT instances, {scores.n_det} detections)")
