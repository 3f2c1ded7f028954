"""``posekit train-detector``: train Mask R-CNN or RetinaMask on a dataset's renders."""
from __future__ import annotations

from pathlib import Path

import click

from ..training.config import BACKBONES

_DETECTORS = ("maskrcnn", "retinamask")
_TRAINSETS = ("cutpaste", "cutpaste+pbr")


@click.command("train-detector")
@click.option("--dataset", "dataset_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="BOP dataset folder (models/ and train_pbr/ or val/ to cut objects from).")
@click.option("--detector", required=True, type=click.Choice(_DETECTORS), help="Network to train.")
@click.option("--trainset", default="cutpaste", show_default=True, type=click.Choice(_TRAINSETS),
              help="Cut-and-paste images, optionally with the dataset's train_pbr renders.")
@click.option("--quick", is_flag=True, help="The quick setting (small net at 320x240, 300 images): minutes on a CPU.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Model folder to write (default: the model store's entry).")
@click.option("--store", "store_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Model store folder (default: $POSEKIT_STORE or ~/.cache/posekit/models).")
@click.option("--no-store", is_flag=True, help="With --out: do not copy the result into the model store.")
@click.option("--backgrounds", type=click.Path(file_okay=False, exists=True, path_type=Path),
              help="Folder of background images (e.g. COCO); default: the dataset's train_pbr scenes with "
                   "the objects inpainted away, and procedural images.")
@click.option("--weights", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="Pretrained checkpoint to start from (torchvision ResNet/Mask R-CNN/RetinaNet state dict).")
@click.option("--backbone", type=click.Choice(BACKBONES),
              help="Backbone [full: resnet50 on cuda, resnet18 on cpu; quick: tiny].")
@click.option("--input-size", type=(int, int), metavar="W H", help="Network input size [full 512 384, quick 320 240].")
@click.option("--images", type=int, help="Cut-and-paste images, 10% for validation [full 10000, quick 300].")
@click.option("--epochs", type=int, help="Most epochs (early stopping may end sooner).")
@click.option("--patience", type=int, help="Epochs without a better validation mAP before stopping.")
@click.option("--lr", type=float, help="Peak learning rate [full: SGD 0.02; quick: AdamW 0.001].")
@click.option("--optimizer", type=click.Choice(("sgd", "adamw")),
              help="SGD, momentum 0.9, L2 1e-5 as the paper [full]; AdamW [quick].")
@click.option("--batch-size", type=int, help="Images per step [full 4, quick 2].")
@click.option("--crops", type=click.Choice(("auto", "train_pbr", "val", "render")),
              help="Where object crops come from [auto: train_pbr, topped up with renders].")
@click.option("--device", default="cpu", show_default=True, help="cpu or cuda.")
@click.option("--seed", type=int, help="Seed of the images, the split and the initialisation [0].")
@click.option("--threads", type=int, default=0, help="torch CPU threads (0: torch's default).")
@click.option("--fresh", is_flag=True, help="Ignore an existing checkpoint in the model folder.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def command(dataset_dir: Path, detector: str, trainset: str, quick: bool, out_dir: Path | None,
            store_dir: Path | None, no_store: bool, backgrounds: Path | None, weights: Path | None,
            backbone: str | None, input_size: tuple[int, int] | None, images: int | None, epochs: int | None,
            patience: int | None, lr: float | None, optimizer: str | None, batch_size: int | None,
            crops: str | None, device: str,
            seed: int | None, threads: int, fresh: bool, quiet: bool) -> None:
    """Train a detector on cut-and-paste images of a dataset's objects and store it.

    Runs again with the same settings resume from the last epoch's checkpoint.
    The model folder (weights.pt, model.onnx, meta.json) goes to --out or the
    model store, where `posekit detect`, `posekit run` and `posekit select` find it.
    """
    from ..datasets import BopDataset
    from ..training.config import TrainConfig
    from ..training.store import ModelStore
    from ..training.train import train_detector

    dataset = BopDataset(dataset_dir)
    config = TrainConfig.preset(
        "quick" if quick else "full", detector, trainset, device=device, threads=threads,
        backgrounds=str(backgrounds) if backgrounds else None, weights=str(weights) if weights else None,
        backbone=backbone, input_size=input_size, images=images, epochs=epochs, patience=patience, lr=lr,
        optimizer=optimizer,
        batch_size=batch_size, crops=crops, seed=seed,
    )
    store = ModelStore(store_dir)
    result = train_detector(dataset, config, out_dir, store=store, save_to_store=not no_store,
                            resume=not fresh, progress=not quiet, echo=click.echo)
    meta = result.meta
    click.echo(f"best validation mask mAP@0.5 {meta['val_map50']:.3f} (box {meta['val_box_map50']:.3f}) at epoch "
               f"{meta['best_epoch']} of {meta['epochs_run']}; {meta['train_seconds']:.0f} s training, "
               f"{meta['train_images_per_s']:.2f} images/s")
    click.echo(f"model folder: {result.path}")
    if not no_store or out_dir is None:
        click.echo(f"model store: {store.entry_dir(dataset.name, detector, trainset)}")
