"""``posekit train-detector``: train any installed trainable detector on a dataset's renders."""
from __future__ import annotations

from pathlib import Path

import click

from ._common import (dataset_option, device_option, out_dir_option, param_option, parse_params, posekit_command,
                      quiet_option, seed_option, show_progress, store_option)

_TRAINSETS = ("cutpaste", "cutpaste+pbr")
_EXAMPLES = [
    "posekit train-detector --dataset data/lmo-like --detector maskrcnn --quick",
    "posekit train-detector --dataset data/lmo-like --detector retinamask --trainset cutpaste+pbr "
    "--out-dir models/lmo-rm --param train.epochs=12",
    "posekit train-detector --dataset data/lmo-like --detector maskrcnn --quick --preview look.png",
    "posekit plugins --kind detector   # those marked [trainable] can be trained",
]


def trainable_detector(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """Click callback: ``value`` must name an installed trainable detector (a usage error otherwise)."""
    if value is None:
        return None
    from ..errors import PluginError
    from ..manager import get_trainable

    try:
        get_trainable(value)
    except PluginError as exc:
        raise click.BadParameter(str(exc), ctx=ctx, param=param) from None
    return value


@posekit_command("train-detector", examples=_EXAMPLES, env=["POSEKIT_STORE", "POSEKIT_DISABLE_PLUGIN_AUTOLOAD"])
@dataset_option(help="BOP dataset folder (models/, and train_pbr/ or val/ to cut objects from).")
@click.option("--detector", required=True, metavar="NAME", callback=trainable_detector,
              help="Trainable detector plugin: maskrcnn, retinamask or an installed third party's "
                   "(`posekit plugins` lists them).")
@click.option("--trainset", default="cutpaste", type=click.Choice(_TRAINSETS),
              help="Cut-and-paste images, optionally with the dataset's train_pbr renders.")
@click.option("--quick", is_flag=True,
              help="The quick setting (EfficientNet-Lite0 from ImageNet at 320x240): minutes on a CPU.")
@out_dir_option(help="Model folder to write (weights.pt, model.onnx, meta.json, checkpoint.pt).",
                default=None)
@store_option()
@click.option("--no-store", is_flag=True, help="With --out-dir: do not copy the result into the model store.")
@click.option("--backgrounds", type=click.Path(file_okay=False, exists=True, path_type=Path), metavar="DIR",
              help="Folder of background images (e.g. COCO); default: the dataset's train_pbr scenes with "
                   "the objects inpainted away, and procedural images.")
@click.option("--weights", type=click.Path(dir_okay=False, exists=True, path_type=Path), metavar="FILE",
              help="Pretrained checkpoint to start from (torchvision ResNet/Mask R-CNN/RetinaNet state dict).")
@click.option("--backbone", metavar="NAME", show_default="efficientnet-lite2 on cuda, efficientnet-lite0 on cpu",
              help="Backbone: tiny, resnet18/34/50, efficientnet-lite0/2, or one the architecture builds itself.")
@click.option("--input-size", type=(int, int), metavar="W H", show_default="full 512 384, quick 320 240",
              help="Network input size in pixels.")
@click.option("--images", type=click.IntRange(min=10), metavar="N", show_default="the setting's",
              help="Cut-and-paste images, 10% for validation.")
@click.option("--epochs", type=click.IntRange(min=1), metavar="N", show_default="the setting's",
              help="Most epochs (early stopping may end sooner).")
@click.option("--patience", type=click.IntRange(min=0), metavar="N", show_default="the setting's",
              help="Epochs without a better validation mAP before stopping.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), show_default="full: SGD 0.02; quick: the preset's",
              help="Peak learning rate.")
@click.option("--optimizer", type=click.Choice(("sgd", "adamw")), show_default="full: sgd; quick: the preset's",
              help="SGD (momentum 0.9, L2 1e-5, as the paper) or AdamW.")
@click.option("--batch-size", type=click.IntRange(min=1), metavar="N", show_default="full 4; quick: the preset's",
              help="Images per step.")
@click.option("--crops", type=click.Choice(("auto", "train_pbr", "val", "render")), show_default="auto",
              help="Where object crops come from (auto: train_pbr, topped up with renders).")
@param_option(kinds=("train",), help="Any training setting, e.g. train.aug_prob=0.5 or train.input_size=320,240 "
                                     "(repeatable; the fields of posekit.training.TrainConfig).")
@device_option()
@seed_option(help="Seed of the images, the split and the initialisation.")
@click.option("--threads", type=click.IntRange(min=0), default=0, help="torch CPU threads (0: torch's default).")
@click.option("--fresh", is_flag=True, help="Ignore an existing checkpoint in the model folder.")
@click.option("--preview", type=click.Path(dir_okay=False, path_type=Path), metavar="FILE.png",
              help="Instead of training: write a picture of 12 training images as the network sees them "
                   "(first epoch's randomisation, labelled instances outlined with their obj_id).")
@quiet_option()
def command(dataset: Path, detector: str, trainset: str, quick: bool, out_dir: Path | None, store: Path | None,
            no_store: bool, backgrounds: Path | None, weights: Path | None, backbone: str | None,
            input_size: tuple[int, int] | None, images: int | None, epochs: int | None, patience: int | None,
            lr: float | None, optimizer: str | None, batch_size: int | None, crops: str | None,
            params: tuple[str, ...], device: str, seed: int, threads: int, fresh: bool, preview: Path | None,
            quiet: bool) -> None:
    """Train a detector on cut-and-paste images of a dataset's objects and store it.

    Any installed trainable detector can be trained: its plugin's record names the
    network. Runs again with the same settings resume from the last epoch's
    checkpoint. The model folder (weights.pt, model.onnx, meta.json) goes to
    --out-dir or the model store, where `posekit detect`, `posekit run` and
    `posekit select` find it.
    """
    from ..datasets import BopDataset
    from ..training.config import TrainConfig, parse_train_params
    from ..training.store import ModelStore
    from ..training.train import train_detector
    from ._common import check_out_dir, check_png_file, write_png

    if out_dir is not None:
        check_out_dir(out_dir, "model folder")
    if preview is not None:
        check_png_file(preview, "--preview")
    data = BopDataset(dataset)
    settings = parse_train_params(parse_params(params, kinds=("train",))["train"])
    options = dict(backgrounds=str(backgrounds) if backgrounds else None, weights=str(weights) if weights else None,
                   backbone=backbone, input_size=input_size, images=images, epochs=epochs, patience=patience, lr=lr,
                   optimizer=optimizer, batch_size=batch_size, crops=crops, seed=seed)
    settings.update({k: v for k, v in options.items() if v is not None})
    config = TrainConfig.preset("quick" if quick else "full", detector, trainset, device=device, threads=threads,
                                **settings)
    if preview is not None:
        from ..training.data import preview as training_preview

        click.echo(str(write_png(preview, training_preview(data, config))))
        return
    model_store = ModelStore(store)
    result = train_detector(data, config, out_dir, store=model_store, save_to_store=not no_store,
                            resume=not fresh, progress=show_progress(quiet), echo=click.echo)
    meta = result.meta
    click.echo(f"best validation mask mAP@0.5 {meta['val_map50']:.3f} (box {meta['val_box_map50']:.3f}) at epoch "
               f"{meta['best_epoch']} of {meta['epochs_run']}; {meta['train_seconds']:.0f} s training, "
               f"{meta['train_images_per_s']:.2f} images/s")
    click.echo(f"model folder: {result.path}")
    if not no_store or out_dir is None:
        click.echo(f"model store: {model_store.entry_dir(data.name, detector, trainset)}")
