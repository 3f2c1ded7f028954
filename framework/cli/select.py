"""``posekit select``: choose a detector x pose x verifier per dataset on validation; write registry.toml."""
from __future__ import annotations

import click

from ._common import (dataset_option, device_option, executor_options, param_option, parse_params, posekit_command,
                      quiet_option, registry_option, registry_path, store_option)

_EXAMPLES = [
    "posekit select --dataset data/lmo-like --quick",
    "posekit select --dataset data/lmo-like --poses ppf-masked --verifiers none,featurepoint --max-time 1.0",
    "posekit select --dataset data/lmo-like --dataset data/ycbv-like --quick --race 1 --keep 1 "
    "--executor processes --workers 2",
    "posekit select --dataset data/lmo --detectors maskrcnn,precomputed "
    "--param detector.path=dets/{dataset}_{split}.json",
    "posekit select --dataset data/tless --quick --pose-variant expand_labels=true",
]


def _csv(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


def parse_variants(values: tuple[str, ...] | list[str]) -> list[dict[str, str]]:
    """``--pose-variant KEY=VALUE[,KEY=VALUE...]`` options -> one dict per option (values still strings)."""
    from ..errors import PosekitError

    out = []
    for item in values:
        pairs = [part.partition("=") for part in item.split(",") if part.strip()]
        if not pairs or any(not sep or not key.strip() for key, sep, _ in pairs):
            raise PosekitError(f"--pose-variant {item!r}: expected KEY=VALUE[,KEY=VALUE...], e.g. expand_labels=true")
        out.append({key.strip(): value.strip() for key, _, value in pairs})
    return out


@posekit_command("select", examples=_EXAMPLES,
                 env=["POSEKIT_REGISTRY", "POSEKIT_STORE", "POSEKIT_CACHE", "POSEKIT_DISABLE_PLUGIN_AUTOLOAD"])
@dataset_option(multiple=True)
@click.option("--detectors", default=None, metavar="A,B,...",
              show_default="every trainable detector, and every other one that can run on the dataset",
              help="Candidate detector plugins (trainable ones are trained per training set).")
@click.option("--trainsets", default="cutpaste,cutpaste+pbr", metavar="A,B",
              help="Training sets of the trainable detectors.")
@click.option("--poses", default="ppf-masked", metavar="A,B,...", help="Candidate pose plugins.")
@click.option("--verifiers", default="none,featurepoint", metavar="A,B,...", help="Candidate verifiers.")
@click.option("--pose-variant", "pose_variant", multiple=True, metavar="KEY=VALUE[,KEY=VALUE...]",
              help="Also score each candidate pose plugin that has these parameters with them set, as a "
                   "combination of its own; the winner's values go to the registry (repeatable; e.g. "
                   "expand_labels=true).")
@param_option(kinds=("detector", "pose", "verifier", "train"),
              help="A parameter of every candidate plugin of KIND that has KEY (e.g. detector.score_threshold=0.1, "
                   "detector.path=dets/{dataset}_{split}.json), or train.KEY=VALUE, a training setting (repeatable).")
@click.option("--quick", is_flag=True, help="Quick training (minutes on a CPU) instead of the full setting.")
@click.option("--keep", type=click.IntRange(min=1), default=2, metavar="N",
              help="Detectors, by validation mask mAP@0.5, whose combinations are scored by AR.")
@click.option("--max-time", type=click.FloatRange(min=0, min_open=True), default=None, metavar="S",
              show_default="no limit", help="Choose the best AR among the combinations under S seconds per image.")
@click.option("--min-gain", type=click.FloatRange(min=0, max=1, max_open=True), default=0.005, show_default=True,
              metavar="AR", help="A slower combination must beat a faster one's validation AR by more than this.")
@click.option("--val-images", type=click.IntRange(min=1), default=None, metavar="N", show_default="all",
              help="Score the combinations on the first N validation images.")
@click.option("--race", "race", type=click.IntRange(min=1), default=None, metavar="EPOCHS",
              help="Race the trainable candidates: all train EPOCHS epochs and are scored on validation, only the "
                   "--keep best train on to the end (saves most of the others' training time). A cut too close to "
                   "call (a candidate below it within 75% of the last survivor's mAP) gets one more epoch for "
                   "those candidates first.")
@click.option("--images", type=click.IntRange(min=10), default=None, metavar="N", show_default="the setting's",
              help="Cut-and-paste training images per candidate.")
@click.option("--epochs", type=click.IntRange(min=1), default=None, metavar="N", show_default="the setting's",
              help="Training epochs per candidate.")
@registry_option(help="registry.toml to update (created when missing; pinned entries are left alone).")
@click.option("--retrain", is_flag=True, help="Train every candidate again, even when the model store has it.")
@store_option()
@device_option(help="Torch device of the training (with --executor ray, one GPU per task on cuda).")
@executor_options
@click.option("--work-dir", default="results/select", show_default=True, metavar="DIR",
              type=click.Path(file_okay=False), help="Folder for each combination's validation results CSV.")
@quiet_option()
def command(dataset, detectors, trainsets, poses, verifiers, pose_variant, params, quick, keep, max_time, min_gain,
            val_images, race, images, epochs, registry, retrain, store, device, executor_name, address, workers,
            work_dir, quiet) -> None:
    """Train and score candidates on validation; write the best combination per dataset to registry.toml.

    Every trainable detector x training set is trained (or taken from the model
    store), the other installed detectors that can run on the dataset are added,
    all are scored by mask mAP@0.5 on the validation split and pruned to the
    --keep best; each survivor's combinations with --poses (and each
    --pose-variant of them) x --verifiers are scored by AR and time per image
    on validation, and the best (under --max-time) goes to registry.toml with
    every combination's scores. One task per candidate runs on --executor
    (processes: one CPU thread each).
    """
    from ..executors import make_executor
    from ..selection import select
    from ..training.config import parse_train_params
    from ._common import check_out_file

    reg = registry_path(registry)
    check_out_file(reg, "registry")
    given = parse_params(params, kinds=("detector", "pose", "verifier", "train"))
    variants = parse_variants(pose_variant)
    overrides = parse_train_params(given.pop("train"))
    overrides.update({k: v for k, v in (("images", images), ("epochs", epochs)) if v is not None})
    # On cuda, each Ray worker asks for one GPU: one training per GPU at a time.
    executor = make_executor(executor_name, address=address, workers=workers,
                             gpus=1 if device.startswith("cuda") else 0)
    results = select(dataset, reg, detectors=_csv(detectors), trainsets=_csv(trainsets), poses=_csv(poses),
                     verifiers=_csv(verifiers), params=given, variants=variants, setting="quick" if quick else "full",
                     train_overrides=overrides, keep=keep, max_time=max_time, min_gain=min_gain, race_epochs=race,
                     val_images=val_images, retrain=retrain, store=store, device=device, executor=executor,
                     work_dir=work_dir, quiet=quiet, echo=lambda m: click.echo(m, err=True))
    for result in results:
        for line in result.lines():
            click.echo(line)
