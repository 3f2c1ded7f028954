"""``posekit synth``: write a synthetic BOP dataset (a profile, or renders of a dataset's models)."""
from __future__ import annotations

from pathlib import Path

import click

from ..synth.profiles import PROFILES  # data only: no numpy-heavy imports


@click.command("synth")
@click.option("--profile", type=click.Choice(sorted(PROFILES)), default=None,
              help="the kind of dataset to make (its objects and scenes)")
@click.option("--models", "models", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="instead of a profile: a BOP models/ folder (or dataset root) to render train_pbr and val for")
@click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="dataset folder to write; its name is the dataset's name")
@click.option("--seed", type=int, default=0, show_default=True, help="the same seed writes the same files")
@click.option("--quick", is_flag=True, help="2 scenes x 10 images per split (for tests and the demo)")
@click.option("--sizes", default="", metavar="SPLIT=SxI,...",
              help="scenes x images per split, e.g. 'train_pbr=4x25,test=0x1' (0 scenes: skip the split)")
@click.option("--width", type=int, default=640, show_default=True, help="image width (profiles only)")
@click.option("--height", type=int, default=480, show_default=True, help="image height (profiles only)")
@click.option("--force", is_flag=True, help="replace split folders (and models/) that already exist")
@click.option("--workers", type=int, default=0, show_default=True,
              help="processes rendering scenes in parallel (0: by the amount of work and the CPU cores); "
                   "the files are the same either way")
def command(profile: str | None, models: Path | None, out: Path, seed: int, quick: bool, sizes: str,
            width: int, height: int, force: bool, workers: int) -> None:
    """Write a synthetic BOP dataset: models, train_pbr / val / test scenes with GT, test targets.

    \b
    posekit synth --profile lmo-like --out data/lmo-like --quick
    posekit synth --models ~/bop/lmo --out data/lmo-train
    """
    from ..errors import PosekitError
    from ..synth import FULL_SIZES, QUICK_SIZES, generate, generate_from_models, parse_sizes

    if (profile is None) == (models is None):
        raise PosekitError("give exactly one of --profile NAME or --models DIR")
    base = dict(QUICK_SIZES if quick else FULL_SIZES)
    if models is not None:
        base = {k: v for k, v in base.items() if k != "test"}
    chosen = parse_sizes(sizes, base) if sizes else None
    if profile is not None:
        report = generate(profile, out, seed, quick=quick, sizes=chosen, width=width, height=height, force=force,
                          workers=workers)
    else:
        report = generate_from_models(models, out, seed, quick=quick, sizes=chosen, force=force, workers=workers)
    parts = ", ".join(f"{k} {v}" for k, v in report.images.items())
    rate = report.total_images / report.seconds if report.seconds > 0 else 0.0
    click.echo(f"{report.root}: {parts} images in {report.seconds:.1f} s ({rate:.2f} images/s)")
