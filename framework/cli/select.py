"""``posekit select``: choose the detector and training set per dataset; write registry.toml."""
from __future__ import annotations

import click


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


@click.command("select")
@click.option("--dataset", "datasets", multiple=True, required=True, type=click.Path(file_okay=False),
              help="BOP dataset folder (repeatable).")
@click.option("--detectors", default="maskrcnn,retinamask", show_default=True, help="Candidate detectors.")
@click.option("--trainsets", default="cutpaste,cutpaste+pbr", show_default=True, help="Candidate training sets.")
@click.option("--quick", is_flag=True, help="Quick training (minutes on a CPU) instead of the full setting.")
@click.option("--by", type=click.Choice(["map", "ar"]), default="map", show_default=True,
              help="Score candidates by mask mAP@0.5, or by the AR of the whole combination, on validation.")
@click.option("--registry", default=None, help="registry.toml to update (default ./registry.toml).")
@click.option("--retrain", is_flag=True, help="Train even when the model store has the candidate.")
@click.option("--store", default=None, help="Model store folder (default $POSEKIT_STORE or ~/.cache/posekit/models).")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--images", type=int, default=None, help="Override the number of cut-and-paste training images.")
@click.option("--epochs", type=int, default=None, help="Override the number of training epochs.")
@click.option("--jobs", type=int, default=1, show_default=True,
              help="Train this many candidates side by side, one process and one CPU thread each "
                   "(on a small machine 2 one-thread trainings beat one with 2 threads).")
@click.option("--race", "race", type=int, default=None, metavar="EPOCHS",
              help="Race the candidates: all train EPOCHS epochs and are scored on validation, then only each "
                   "dataset's leader trains to the end (saves most of the losers' training time).")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def command(datasets, detectors, trainsets, quick, by, registry, retrain, store, device, images, epochs,
            jobs, race, quiet) -> None:
    """Train (or reuse) every detector x training set, score on validation, write the best to registry.toml."""
    from ..select import select, train_candidates
    from ._common import registry_path

    overrides = {k: v for k, v in (("images", images), ("epochs", epochs)) if v is not None}
    setting = "quick" if quick else "full"
    if jobs > 1:
        train_candidates(datasets, detectors=_csv(detectors), trainsets=_csv(trainsets), setting=setting, jobs=jobs,
                         retrain=retrain, store=store, device=device, train_overrides=overrides,
                         progress=not quiet, echo=lambda m: click.echo(m, err=True), race_epochs=race)
        retrain = False
    for root in datasets:
        result = select(root, registry_path(registry), detectors=_csv(detectors), trainsets=_csv(trainsets),
                        setting=setting, by=by, retrain=retrain, store=store, device=device,
                        progress=not quiet, echo=lambda m: click.echo(m, err=True), train_overrides=overrides,
                        race_epochs=race)
        for line in result.lines():
            click.echo(line)
