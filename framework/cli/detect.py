"""``posekit detect``: run a detector alone and write BOP default-detection JSON."""
from __future__ import annotations

import time
from pathlib import Path

import click


def _has_gt(split, keys) -> bool:
    return any(split.gt(*k) for k in keys)


@click.command("detect")
@click.option("--dataset", "dataset_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="BOP dataset folder.")
@click.option("--split", default="test", show_default=True, help="Split to run on.")
@click.option("--detector", required=True, help="Detector plugin name (maskrcnn, retinamask, oracle, ...).")
@click.option("--model", "model_dir", type=click.Path(file_okay=False, exists=True, path_type=Path),
              help="Trained detector folder (from `train-detector --out`); default: the model store's entry.")
@click.option("--trainset", default="", help="With no --model: the store entry's training set (default: best).")
@click.option("--store", "store_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Model store folder (default: $POSEKIT_STORE or ~/.cache/posekit/models).")
@click.option("--runtime", type=click.Choice(("onnx", "torch")), help="Inference runtime [onnx].")
@click.option("--device", help="cpu or cuda [cpu].")
@click.option("--score-threshold", type=float, help="Drop detections scoring lower [the plugin's default].")
@click.option("--param", "params", multiple=True, metavar="KEY=VALUE",
              help="Any other detector parameter (repeatable); VALUE is a TOML literal or a bare string.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Detections JSON to write.")
@click.option("--limit", type=int, help="Only the first N images (those with targets, in file order).")
@click.option("--all-images", is_flag=True, help="Every image of the split, not only those with targets.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def command(dataset_dir: Path, split: str, detector: str, model_dir: Path | None, trainset: str,
            store_dir: Path | None, runtime: str | None, device: str | None, score_threshold: float | None,
            params: tuple[str, ...], out_path: Path, limit: int | None, all_images: bool, quiet: bool) -> None:
    """Detect objects in a split's images; print mask and box mAP@0.5 when the split has GT."""
    from tqdm import tqdm

    from ..datasets import BopDataset
    from ..detections_io import write_detections
    from ..manager import get_plugin
    from ._common import parse_params

    dataset = BopDataset(dataset_dir)
    bop_split = dataset.split(split)
    options = parse_params(tuple(f"detector.{p}" for p in params))["detector"]
    learned = detector in ("maskrcnn", "retinamask")
    for key, value in (("model", str(model_dir) if model_dir else None), ("runtime", runtime), ("device", device),
                       ("score_threshold", score_threshold)):
        if value is not None:
            options[key] = value
    if learned:
        options.setdefault("trainset", trainset)
        options.setdefault("store", str(store_dir) if store_dir else "")
    plugin = get_plugin("detector", detector, **options)
    plugin.setup(bop_split)
    keys = bop_split.image_keys() if all_images else bop_split.target_keys()
    keys = keys[:limit] if limit else keys
    dets, times = {}, {}
    for frame in tqdm(bop_split.frames(keys), total=len(keys), desc=f"{detector} on {split}", unit="img",
                      disable=quiet):
        start = time.perf_counter()
        dets[frame.key] = plugin.detect(frame)
        times[frame.key] = time.perf_counter() - start
    write_detections(out_path, dets, times)
    n = sum(len(v) for v in dets.values())
    mean_t = sum(times.values()) / max(len(times), 1)
    images = f"{len(keys)} image{'s' if len(keys) != 1 else ''}"
    click.echo(f"{n} detections in {images} ({mean_t:.3f} s per image) -> {out_path}")
    if keys and _has_gt(bop_split, keys):
        from ..metrics.detection import split_detection_map

        scores = split_detection_map(bop_split, dets)
        click.echo(f"mask mAP@0.5 {scores.mask_map50:.4f}, box mAP@0.5 {scores.box_map50:.4f} "
                   f"({scores.n_gt} GT instances, {scores.n_det} detections)")
