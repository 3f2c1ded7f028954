"""``posekit demo``: the main job on embedded synthetic data (what ``make demo`` runs).

1. ``posekit synth --quick`` for each profile (LM-O-, T-LESS-, IC-BIN-, YCB-V-like);
2. ``posekit select --quick --race 1``: race Mask R-CNN and RetinaMask per dataset (both train
   1 epoch and are scored on validation), then train the leader on to 6 epochs;
3. ``posekit compare``: the selected hybrid against full-scene PPF voting on the same test images;
4. print the table and the pictures' paths.

Everything goes under ``--out`` (data, model store, caches, registry, results), so
a rerun reuses what is done. No network is needed.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import click

PROFILES = ("lmo-like", "tless-like", "icbin-like", "ycbv-like")


_START = time.perf_counter()


def _step(title: str) -> None:
    minutes, seconds = divmod(int(time.perf_counter() - _START), 60)
    click.echo(f"\n== [{minutes}:{seconds:02d}] {title}", err=True)


@click.command("demo")
@click.option("--out", "out_dir", default="demo-out", show_default=True, type=click.Path(file_okay=False),
              help="Folder for everything the demo writes.")
@click.option("--profiles", default=",".join(PROFILES), show_default=True, help="Synthetic profiles to run.")
@click.option("--images", type=int, default=2, show_default=True,
              help="Test images per dataset on which baseline and hybrid are compared.")
@click.option("--detectors", default="maskrcnn,retinamask", show_default=True, help="Candidates for selection.")
@click.option("--trainsets", default="cutpaste+pbr", show_default=True,
              help="Training sets for selection (the full experiment uses cutpaste,cutpaste+pbr).")
@click.option("--train-images", type=int, default=150, show_default=True,
              help="Cut-and-paste images per detector candidate (the quick setting has 300).")
@click.option("--train-epochs", type=int, default=6, show_default=True,
              help="Epochs of the selected detector (the race's winner).")
@click.option("--race", "race", type=int, default=1, show_default=True,
              help="Epochs every candidate trains before the choice (0: train every candidate to the end).")
@click.option("--baseline-stride", type=int, default=10, show_default=True,
              help="ppf-full's reference-point stride in the demo (the full experiment uses its default, 5).")
@click.option("--seed", type=int, default=0, show_default=True)
def command(out_dir, profiles, images, detectors, trainsets, train_images, train_epochs, race, baseline_stride,
            seed) -> None:
    """Synthetic data -> detector selection -> hybrid vs full-scene baseline, in about 15 minutes on 2 cores."""
    from ..compare import compare, plot_ar_vs_time, pose_overlays, write_json
    from ..registry import Registry
    from ..executors import ProcessExecutor
    from ..select import select, train_candidates
    from ..synth import generate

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
    names = [p.strip() for p in profiles.split(",") if p.strip()]
    _step(f"1/4 synthetic data ({', '.join(names)}, quick size)")
    for name in names:
        root = out / "data" / name
        if (root / "posekit_synth.json").exists() and (root / "test_targets_bop19.json").exists():
            click.echo(f"{name}: already generated, reusing {root}", err=True)
        else:
            generate(name, root, seed=seed, quick=True, progress=True, workers=2)
        roots.append(root)
    overrides = {k: v for k, v in (("images", train_images), ("epochs", train_epochs)) if v is not None}
    dets = [d for d in detectors.split(",") if d]
    tsets = [t for t in trainsets.split(",") if t]
    race_epochs = race if race and race < train_epochs else None
    how = (f"race: all train {race_epochs} epoch{'s' if race_epochs != 1 else ''}, each dataset's leader on to {train_epochs}" if race_epochs
           else f"{train_epochs} epochs each")
    _step(f"2/4 detector training ({len(dets) * len(tsets) * len(roots)} candidates, 2 at a time, quick setting; "
          f"{how})")
    train_candidates(roots, detectors=dets, trainsets=tsets, setting="quick", jobs=2,
                     train_overrides=overrides or None, echo=lambda m: click.echo(m, err=True),
                     race_epochs=race_epochs)
    _step("3/4 detector selection (mask mAP@0.5 on each dataset's val split)")
    for root in roots:
        result = select(root, registry_file, detectors=dets, trainsets=tsets, setting="quick", progress=True,
                        echo=lambda m: click.echo(m, err=True), train_overrides=overrides or None,
                        race_epochs=race_epochs)
        for line in result.lines():
            click.echo(line, err=True)
    _step(f"4/4 hybrid vs full-scene baseline on the first {images} test images of each dataset")
    comp = compare(roots, out / "results", registry=Registry.load(registry_file), limit=images,
                   baseline_overrides={"pose": {"ref_stride": baseline_stride}}, progress=True,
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
        "  posekit synth --profile lmo-like --out data/lmo-like          # and the other profiles\n"
        "  posekit select --dataset data/lmo-like                        # maskrcnn, retinamask x cutpaste, cutpaste+pbr\n"
        "  posekit compare --dataset data/lmo-like [--dataset ...] --json cmp.json --plot cmp.png"
    )
