"""``posekit demo``: the main job on embedded synthetic data (what ``make demo`` runs).

1. ``posekit synth --quick`` for each profile (LM-O-, T-LESS-, IC-BIN-, YCB-V-like);
2. ``posekit select --quick --race 1 --keep 1``: every installed trainable detector (Mask
   R-CNN, RetinaMask, a third party's) trains 1 epoch per dataset and is scored on
   validation (a race too close to call: 2 epochs for the close ones); each dataset's
   leader trains on to 6 epochs, and its combinations with
   {ppf-masked, ppf-masked[expand_labels=true]} x {none, featurepoint} are scored by AR
   and time per image on the first validation images;
3. ``posekit compare``: the selected hybrid against full-scene PPF voting on the same test images,
   and the table and the pictures' paths.

Everything goes under ``--out-dir`` (data, model store, caches, registry, results), so
a rerun reuses what is done. No network is needed.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import click

from ._common import out_dir_option, posekit_command, quiet_option, seed_option, show_progress

PROFILES = ("lmo-like", "tless-like", "icbin-like", "ycbv-like")
#: The quick setting as the demo trims it to fit its 15 minutes, besides the images and epochs
#: (options): Mask R-CNN's box MLP at 128 units instead of the quick setting's 1024, which train
#: a quarter to two fifths longer and add about 30 ms per image (84 -> 113 ms: 300 proposals
#: through a 3136 x 1024 layer); the 4-convolution mask head stays (docs/detectors.md, the quick setting's heads).
DEMO_TRAINING = {"box_width": 128}
_START = time.perf_counter()


def _step(title: str) -> None:
    minutes, seconds = divmod(int(time.perf_counter() - _START), 60)
    click.echo(f"\n== [{minutes}:{seconds:02d}] {title}", err=True)


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


@posekit_command("demo", examples=["posekit demo", "posekit demo --out-dir /tmp/demo --profiles lmo-like --images 1"],
                 env=["POSEKIT_STORE", "POSEKIT_CACHE", "POSEKIT_DISABLE_PLUGIN_AUTOLOAD"])
@out_dir_option(default="demo-out", help="Folder for everything the demo writes (data, models, caches, results).")
@click.option("--profiles", default=",".join(PROFILES), help="Synthetic profiles to run.")
# 20, every test image of the quick profiles: on the first 4 the speed-up moved with which images they were
# (tless-like's first four are its slowest for the hybrid; within one run 8.1 / 11.4 / 9.2x on 4 against 8.6 / 12.4 /
# 9.7x on 20, seeds 0-2, 2026-12-24), and on 2 images one profile's AR moved by +-0.3 between seeds. The 16 more
# images a profile took the comparison from 0.7-0.8 to 2.1-2.3 min (in a slow hour of the host).
@click.option("--images", type=click.IntRange(min=1), default=20,
              help="Test images per dataset on which baseline and hybrid are compared.")
@click.option("--detectors", default="", metavar="A,B,...", show_default="every installed trainable detector",
              help="Trainable detectors raced on each dataset.")
@click.option("--trainsets", default="cutpaste+pbr",
              help="Training sets for selection (the full experiment uses cutpaste,cutpaste+pbr).")
@click.option("--train-images", type=click.IntRange(min=10), default=150,
              help="Cut-and-paste images per detector candidate (the quick setting has 300).")
@click.option("--train-epochs", type=click.IntRange(min=1), default=6,
              help="Epochs of the selected detector (the race's winner).")
@click.option("--race", "race", type=click.IntRange(min=0), default=1,
              help="Epochs every candidate trains before the choice (0: train every candidate to the end).")
# 6: on 3, the tless-like variant's gain (+0.015 to +0.076 on 20 test images) showed on seed 0 only, on 6 on
# seeds 0 and 2; the other choices stayed (demo seeds 0-2). 3 more images cost about 10 s of the selection.
@click.option("--val-images", type=click.IntRange(min=1), default=6,
              help="Validation images on which each dataset's combinations are scored by AR and time.")
@click.option("--pose-variant", "pose_variant", multiple=True, default=("expand_labels=true",), show_default=True,
              metavar="KEY=VALUE[,...]|none",
              help="ppf-masked variants the selection also scores (repeatable; none: the plain plugin only).")
@click.option("--baseline-stride", type=click.IntRange(min=1), default=None, show_default="ppf-full's own",
              help="ppf-full's reference-point stride in the demo (the speed ratio is measured against ppf-full's "
                   "own default).")
@seed_option()
@quiet_option()
def command(out_dir, profiles, images, detectors, trainsets, train_images, train_epochs, race, val_images,
            pose_variant, baseline_stride, seed, quiet) -> None:
    """Synthetic data -> selection -> hybrid vs full-scene baseline, in about 15 minutes on 2 cores."""
    from ..compare import compare, plot_ar_vs_time, pose_overlays, write_json
    from ..executors import ProcessExecutor
    from ..manager import list_trainable
    from ..registry import Registry
    from ..selection import select
    from ..selection.candidates import variant_label
    from ..synth import generate
    from .select import parse_variants

    variants = parse_variants([v for v in pose_variant if v.strip().lower() != "none"])

    global _START
    start = _START = time.perf_counter()
    out = Path(out_dir)
    os.environ.setdefault("POSEKIT_STORE", str(out / "store"))
    os.environ.setdefault("POSEKIT_CACHE", str(out / "cache"))
    registry_file = out / "registry.toml"
    if not registry_file.exists():
        out.mkdir(parents=True, exist_ok=True)
        template = Path(__file__).resolve().parents[2] / "registry.toml"
        if template.is_file():
            shutil.copyfile(template, registry_file)
    roots = []
    names = _csv(profiles)
    _step(f"1/3 synthetic data ({', '.join(names)}, quick size)")
    for name in names:
        root = out / "data" / name
        if (root / "posekit_synth.json").exists() and (root / "test_targets_bop19.json").exists():
            click.echo(f"{name}: already generated, reusing {root}", err=True)
        else:
            generate(name, root, seed=seed, quick=True, progress=show_progress(quiet), workers=2)
        roots.append(root)
    dets = _csv(detectors) or [r.name for r in list_trainable()]
    tsets = _csv(trainsets)
    race_epochs = race if race and race < train_epochs else None
    how = (f"race: all train {race_epochs} epoch{'s' if race_epochs != 1 else ''} (one more where too close to "
           f"call), each dataset's leader on to {train_epochs}" if race_epochs else f"{train_epochs} epochs each")
    poses = ", ".join(variant_label("ppf-masked", d) for d in [{}, *variants])
    _step(f"2/3 selection: {', '.join(dets)} x {', '.join(tsets)} on {len(roots)} datasets, 2 at a time, quick "
          f"setting ({how}); the leader's {poses} x none/featurepoint scored on {val_images} val images")
    selections = select(roots, registry_file, detectors=dets, trainsets=tsets, poses=["ppf-masked"],
                        verifiers=["none", "featurepoint"], variants=variants, setting="quick",
                        train_overrides={**DEMO_TRAINING, "images": train_images, "epochs": train_epochs}, keep=1,
                        race_epochs=race_epochs, val_images=val_images, executor=ProcessExecutor(workers=2),
                        work_dir=out / "results" / "select", quiet=quiet, echo=lambda m: click.echo(m, err=True))
    for result in selections:
        for line in result.lines():
            click.echo(line, err=True)
    _step(f"3/3 hybrid vs full-scene baseline on the first {images} test images of each dataset")
    comp = compare(roots, out / "results", registry=Registry.load(registry_file), limit=images,
                   baseline_overrides={"pose": {"ref_stride": baseline_stride}} if baseline_stride else None,
                   progress=show_progress(quiet),
                   executor=ProcessExecutor(workers=2))
    json_path = out / "comparison.json"
    write_json(comp, json_path)
    plot = plot_ar_vs_time(comp, out / "ar_vs_time.png")
    overlays = pose_overlays(comp, roots, out / "overlays", per_dataset=1)
    wall = time.perf_counter() - start
    click.echo("\nposekit demo: the paper's Table 2 on this machine (synthetic quick data)\n")
    click.echo(comp.table())
    click.echo(f"\nwall time {wall / 60:.1f} min")
    click.echo(f"json:     {json_path}\nplot:     {plot}")
    for path in overlays:
        click.echo(f"overlay:  {path}")
    click.echo(
        "\nThe full-size experiment (larger data, full training, all candidates, the baseline's own defaults):\n"
        "  posekit synth --profile lmo-like --out-dir data/lmo-like        # and the other profiles\n"
        "  posekit select --dataset data/lmo-like --max-time 1.0          # every trainable detector x training set\n"
        "  posekit compare --dataset data/lmo-like [--dataset ...] --json cmp.json --plot cmp.png"
    )
