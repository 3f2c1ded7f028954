"""AR against time for the PPF estimators' knobs: one setting per knob value, all of them on each image in turn.

Every setting is the variant's defaults (plus ``--param`` overrides) with one
knob changed; the first row is the defaults themselves. The settings run one
after another on each image, in an order that rotates from image to image, so
that a host whose speed drifts (this project's 2-core machines move 2-3x
within minutes) slows every setting alike; the table's time column is the
median over the images of each setting's time over the default's time on the
same image, which that drift does not move::

    python -m posekit.plugins.pose.ppf.knobs --dataset data/lmo-like --variant full --limit 20 \\
        --knob ref_stride=10,20,80 --knob sample_step=0.06,0.07 --knob max_partners=2000,500

``ppf-full`` searches each target object in the whole scene; ``ppf-masked``
searches inside the ground-truth visible masks (the oracle detector), so its
table is the pose stage's alone. AR is BOP 19's, on the same images for all
settings.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["KnobSetting", "sweep", "format_sweep", "parse_knob", "main"]


@dataclass
class KnobSetting:
    """One row of the sweep: the knob and value changed (None, None: the defaults), its results and times.

    Attributes:
        seconds: per image, the estimator's time on it (in the images' order).
        ratios: per image, ``seconds`` over the default setting's on the same image.
        ar: BOP 19 average recall on the images (None before :func:`sweep` evaluates it).
    """

    knob: str | None
    value: Any
    params: dict[str, Any]
    seconds: list[float] = field(default_factory=list)
    ratios: list[float] = field(default_factory=list)
    rows: list = field(default_factory=list)
    ar: float | None = None

    @property
    def label(self) -> str:
        return "defaults" if self.knob is None else f"{self.knob}={self.value}"


def parse_knob(text: str) -> tuple[str, list[Any]]:
    """``"ref_stride=10,20"`` -> ("ref_stride", [10, 20]) (values read as JSON where they parse)."""
    key, sep, values = text.partition("=")
    items = [v.strip() for v in values.split(",") if v.strip()]
    if not sep or not key.strip() or not items:
        raise ValueError(f"--knob {text!r}: write KEY=V1,V2,..., e.g. ref_stride=10,20")
    out = []
    for v in items:
        try:
            out.append(json.loads(v))
        except json.JSONDecodeError:
            out.append(v)
    return key.strip(), out


def sweep(
    dataset: Any,
    split: str = "test",
    *,
    variant: str = "full",
    knobs: Mapping[str, Sequence[Any]],
    params: Mapping[str, Any] | None = None,
    limit: int | None = None,
    clock=time.perf_counter,
    progress: bool = False,
) -> list[KnobSetting]:
    """Run the defaults and every knob value of ``variant`` ("full" or "masked") on the first ``limit`` images.

    Args:
        knobs: parameter name -> values tried, one setting per value (the others at their defaults).
        params: overrides applied to every setting, the defaults' row included.
        clock: what the images are timed with (``time.process_time`` on a busy machine).

    Returns:
        The settings, the defaults first, each with its per-image times, time ratios and AR.

    Raises:
        posekit.errors.ParamError: a knob or value the estimator does not accept (before any image runs).
        posekit.errors.DatasetError: not one image could be run (an image that fails, its frame or any
            setting's estimate, is left out for every setting, with a message on stderr).
    """
    from posekit.datasets import BopDataset
    from posekit.errors import DatasetError
    from posekit.manager import get_plugin
    from posekit.metrics import evaluate
    from posekit.pipeline import image_targets
    from posekit.results import ResultRow

    from .estimator import PPFFull, PPFMasked

    if variant not in ("full", "masked"):
        raise ValueError(f"variant {variant!r}: use full or masked")
    cls = PPFFull if variant == "full" else PPFMasked
    base = dict(params or {})
    settings = [KnobSetting(None, None, base)]
    settings += [KnobSetting(k, v, {**base, k: v}) for k, values in knobs.items() for v in values]
    estimators = [cls(**s.params) for s in settings]  # every value checked before the first image
    ds = dataset if isinstance(dataset, BopDataset) else BopDataset(Path(dataset))
    sp = ds.split(split)
    keys = sp.target_keys()[:limit] if limit else sp.target_keys()
    targets = image_targets(sp)
    oracle = None
    if variant == "masked":
        oracle = get_plugin("detector", "oracle")
        oracle.setup(sp)
    for est in estimators:
        est.setup(sp)  # model tables built (or loaded) before any clock runs
    n = len(settings)
    done = []
    for i, key in enumerate(keys):
        took, rows = [0.0] * n, [[] for _ in range(n)]
        try:
            frame = sp.frame(*key)
            models = {o: sp.models[o] for o in targets.get(key, sorted(sp.models)) if o in sp.models}
            dets = None if oracle is None else [d for d in oracle.detect(frame) if d.obj_id in models]
            for j in [(i + k) % n for k in range(n)]:  # each image starts with another setting
                t0 = clock()
                hyps = estimators[j].estimate(frame, dets, models)
                took[j] = clock() - t0
                rows[j] = [ResultRow(key[0], key[1], h.obj_id, h.score, h.pose.R, h.pose.t, took[j]) for h in hyps]
        except (KeyboardInterrupt, MemoryError):
            raise
        except Exception as exc:  # one bad frame must not end the sweep: it is left out for every setting
            print(f"scene {key[0]} image {key[1]}: skipped for every setting ({type(exc).__name__}: {exc})",
                  file=sys.stderr, flush=True)
            continue
        done.append(key)
        for j, s in enumerate(settings):
            s.rows += rows[j]
            s.seconds.append(took[j])
            s.ratios.append(took[j] / max(took[0], 1e-9))
        if progress:
            print(f"[{i + 1}/{len(keys)}] scene {key[0]} image {key[1]}: "
                  + ", ".join(f"{s.label} {t:.2f} s" for s, t in zip(settings, took)), flush=True)
    if not done:
        raise DatasetError(f"{ds.root}: no {split} image could be run ({len(keys)} tried; see the messages above)")
    for s in settings:
        s.ar = evaluate(ds, split, s.rows, progress=False, keys=done).ar
    return settings


def format_sweep(settings: Sequence[KnobSetting], dataset: str = "", variant: str = "full") -> str:
    """A markdown table: setting, AR (and its change), seconds per image (median, range), time against the defaults."""
    default = settings[0]
    lines = [f"ppf-{variant} knobs on {dataset}, {len(default.seconds)} images "
             f"(time: the median over the images of each setting's time / the defaults' on the same image)", "",
             "| setting | AR | AR change | s per image, median (range) | time vs defaults |",
             "| --- | --- | --- | --- | --- |"]
    for s in settings:
        ar = "-" if s.ar is None else f"{s.ar:.3f}"
        change = "" if s is default or s.ar is None or default.ar is None else f"{s.ar - default.ar:+.3f}"
        if s.seconds:
            secs = f"{statistics.median(s.seconds):.3f} ({min(s.seconds):.3f}-{max(s.seconds):.3f})"
            ratio = f"{statistics.median(s.ratios):.2f}x"
        else:
            secs, ratio = "-", "-"
        lines.append(f"| {s.label} | {ar} | {change} | {secs} | {ratio} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: ``python -m posekit.plugins.pose.ppf.knobs --dataset DIR --knob KEY=V1,V2``."""
    from posekit.errors import PosekitError

    from .profile import _params

    ap = argparse.ArgumentParser(prog="python -m posekit.plugins.pose.ppf.knobs",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True, help="BOP dataset folder")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, default=None, help="first N target images")
    ap.add_argument("--variant", default="full", choices=("full", "masked"))
    ap.add_argument("--knob", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="a parameter and the values tried (repeatable)")
    ap.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                    help="an override applied to every setting (repeatable)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as a one-thread worker)")
    ap.add_argument("--cpu-time", action="store_true", help="time in CPU seconds of this process")
    ap.add_argument("--json", default=None, help="also write the table's figures to this JSON file")
    args = ap.parse_args(argv)
    if not args.knob:
        ap.error("give at least one --knob KEY=V1,V2,...")
    try:
        knobs = dict(parse_knob(k) for k in args.knob)
    except ValueError as exc:
        ap.error(str(exc))
    import torch

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    try:
        settings = sweep(args.dataset, args.split, variant=args.variant, knobs=knobs, params=_params(args.param),
                         limit=args.limit, clock=time.process_time if args.cpu_time else time.perf_counter,
                         progress=True)
    except PosekitError as exc:
        raise SystemExit(f"error: {exc}") from None
    print(format_sweep(settings, Path(args.dataset).name, args.variant))
    if args.json:
        Path(args.json).write_text(json.dumps([
            {"setting": s.label, "knob": s.knob, "value": s.value, "ar": s.ar, "seconds": s.seconds,
             "median_ratio": statistics.median(s.ratios) if s.ratios else None} for s in settings], indent=1))


if __name__ == "__main__":
    main()
