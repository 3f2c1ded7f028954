"""``posekit synth``: write a synthetic BOP dataset (a profile, or renders of a dataset's models)."""
from __future__ import annotations

from pathlib import Path

import click

from ..synth.profiles import PROFILES  # data only: no numpy-heavy imports
from ._common import (
    check_out_dir,
    out_dir_option,
    posekit_command,
    quiet_option,
    removing_new_dirs,
    seed_option,
    show_progress,
)


def _moved_out(ctx: click.Context, param: click.Parameter, value) -> None:
    if value is not None:
        raise click.UsageError("synth writes a folder: give it as --out-dir DIR (--out is always a file in posekit)",
                               ctx=ctx)


def _range(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[int, int] | None:
    """Click callback: ``"MIN-MAX"`` (or one number) -> (MIN, MAX) with 0 <= MIN <= MAX."""
    if value is None:
        return None
    parts = value.split("-")
    try:
        lo, hi = (int(parts[0]), int(parts[-1])) if len(parts) in (1, 2) else (None, None)
    except ValueError:
        lo = hi = None
    if lo is None or not 0 <= lo <= hi:
        raise click.BadParameter(f"{value!r}: give MIN-MAX with 0 <= MIN <= MAX, e.g. 10-20", ctx=ctx, param=param)
    return lo, hi


@posekit_command(
    "synth",
    examples=[
        "posekit synth --profile lmo-like --out-dir data/lmo-like --quick",
        "posekit synth --profile tless-like --out-dir data/tless-like --sizes train_pbr=4x25,val=2x10,test=2x10",
        "posekit synth --models ~/bop/lmo --out-dir data/lmo-train   # train_pbr and val for real models",
        "posekit synth --models ~/bop/lmo --out-dir data/lmo-desk --distractors 12-20   # a cluttered desk",
    ],
)
@click.option("--profile", type=click.Choice(sorted(PROFILES)), default=None,
              help="The kind of dataset to make (its objects and scenes).")
@click.option("--models", "models", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              metavar="DIR",
              help="Instead of a profile: a BOP models/ folder (or dataset root) to render train_pbr and val for.")
@out_dir_option(required=True, help="Dataset folder to write (models/, splits, test targets); its name is the "
                                    "dataset's name.")
@click.option("--out", "old_out", hidden=True, default=None, expose_value=False, callback=_moved_out)
@seed_option(help="The same seed writes the same files, bit for bit.")
@click.option("--quick", is_flag=True, help="2 scenes x 10 images per split (for tests and the demo).")
@click.option("--sizes", default="", metavar="SPLIT=SxI,...", show_default="by --quick or the full sizes",
              help="Scenes x images per split, e.g. 'train_pbr=4x25,test=0x1' (0 scenes: skip the split).")
@click.option("--width", type=click.IntRange(min=16), default=640, metavar="PX", help="Image width in pixels (profiles only).")
@click.option("--height", type=click.IntRange(min=16), default=480, metavar="PX", help="Image height in pixels (profiles only).")
@click.option("--force", is_flag=True, help="Replace split folders (and models/) that already exist.")
@click.option("--workers", type=click.IntRange(min=0), default=0, metavar="N",
              help="Processes rendering scenes in parallel (0: by the amount of work and the CPU cores); "
                   "the files are the same either way.")
@click.option("--renderer", type=click.Choice(["raycast", "pathtrace"]), default="raycast", show_default=True,
              help="How the colour images are made: posekit's raycaster, or mitsuba 3's path tracer (soft shadows, "
                   "bounced light, glossy coatings; needs `pip install 'posekit[pathtrace]'`). Depth, masks and poses "
                   "are the raycaster's either way: the same seed gives the same scenes and ground truth.")
@click.option("--spp", type=click.IntRange(min=1), default=32, show_default=True, metavar="N",
              help="Samples per pixel of --renderer pathtrace (noise falls as 1/sqrt(N), time grows with N).")
@click.option("--distractors", default=None, metavar="MIN-MAX", callback=_range, show_default="3-6",
              help="With --models: non-target things (YCB scans, boxes, cans) dropped around the targets of each "
                   "scene, e.g. 10-20 for a cluttered desk.")
@click.option("--distance", default=None, metavar="MIN-MAX", callback=_range,
              show_default="3.5 to 6.5 median model diameters",
              help="With --models: camera distance to the scene's centre in mm, e.g. the test images' range "
                   "(LM-O's objects are 660-1280 mm from its camera), so that the renders show the objects at "
                   "the test's sizes.")
@quiet_option()
def command(profile: str | None, models: Path | None, out_dir: Path, seed: int, quick: bool, sizes: str,
            width: int, height: int, force: bool, workers: int, renderer: str, spp: int,
            distractors: tuple[int, int] | None, distance: tuple[int, int] | None, quiet: bool) -> None:
    """Write a synthetic BOP dataset: models, train_pbr / val / test scenes with GT, test targets."""
    from ..errors import PosekitError
    from ..synth import (
        FULL_SIZES,
        QUICK_SIZES,
        generate,
        generate_from_models,
        parse_sizes,
    )
    from ..synth.pathtrace import PathTraceSettings

    if (profile is None) == (models is None):
        raise PosekitError("give exactly one of --profile NAME or --models DIR")
    for name, value in (("--distractors", distractors), ("--distance", distance)):
        if value is not None and models is None:
            raise PosekitError(f"{name} goes with --models (a profile fixes its own)")
    if distance is not None and distance[0] == 0:
        raise PosekitError(f"--distance {distance[0]}-{distance[1]}: the camera must be further than 0 mm")
    base = dict(QUICK_SIZES if quick else FULL_SIZES)
    if models is not None:
        base = {k: v for k, v in base.items() if k != "test"}
    chosen = parse_sizes(sizes, base) if sizes else None
    check_out_dir(out_dir, "dataset folder")
    progress = show_progress(quiet)
    pathtraced = PathTraceSettings(spp=spp) if renderer == "pathtrace" else None
    with removing_new_dirs(out_dir):
        if profile is not None:
            report = generate(profile, out_dir, seed, quick=quick, sizes=chosen, width=width, height=height,
                              force=force, workers=workers, progress=progress, pathtraced=pathtraced)
        else:
            report = generate_from_models(models, out_dir, seed, quick=quick, sizes=chosen, force=force,
                                          workers=workers, progress=progress, pathtraced=pathtraced,
                                          distractors=distractors, distance_mm=distance)
    parts = ", ".join(f"{k} {v}" for k, v in report.images.items())
    rate = report.total_images / report.seconds if report.seconds > 0 else 0.0
    click.echo(f"{report.root}: {parts} images in {report.seconds:.1f} s ({rate:.2f} images/s)")
