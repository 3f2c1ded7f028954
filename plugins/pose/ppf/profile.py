"""Where the PPF estimators spend their time: a per-stage profile over a dataset split.

Both variants run on the same frames in one process: ``ppf-masked`` on the
ground-truth visible masks (the oracle detector, so that the pose stage is
measured alone; optionally followed by the ``featurepoint`` resolver) and
``ppf-full`` over the whole scene for the image's target objects. For each
image the estimator's own stage clocks (:attr:`PPFVoting.timings`) are read
before and after, so the table says which stage explains a slow image::

    python -m posekit.plugins.pose.ppf.profile --dataset data/lmo-like --limit 5
    python -m posekit.plugins.pose.ppf.profile --dataset data/ycbv-like --variants masked --verifier featurepoint

``make bench`` prints the same table for a small synthetic split. Timings are
wall-clock seconds of this process; on a shared machine compare variants
within one run, not across runs.
"""
from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["ImageProfile", "Profile", "STAGES", "profile_split", "format_profile", "main"]

#: Stages in pipeline order (PPFVoting.timings keys, then the verifier's, prefixed "verifier ").
STAGES = ("cloud", "normals", "sample", "vote", "peaks", "cluster", "score", "icp", "render")
_VERIFIER_STAGES = ("verifier render", "verifier evidence", "verifier prep")


@dataclass
class ImageProfile:
    """One image under one variant.

    Attributes:
        key: (scene_id, im_id).
        instances: detections voted for (masked) or target objects searched (full).
        seconds: wall-clock seconds of the whole image (pose stage, and verifier if any).
        stages: seconds per stage (see :data:`STAGES`).
    """

    key: tuple[int, int]
    instances: int
    seconds: float
    stages: dict[str, float] = field(default_factory=dict)


@dataclass
class Profile:
    """Per-image profiles of each variant ("masked", "full") on the same frames."""

    dataset: str
    images: dict[str, list[ImageProfile]] = field(default_factory=dict)
    rows: dict[str, list] = field(default_factory=dict)  # results rows per variant (posekit.results.ResultRow)
    threads: int = 1


def _delta(after: Mapping[str, float], before: Mapping[str, float]) -> dict[str, float]:
    return {k: after[k] - before.get(k, 0.0) for k in after if after[k] - before.get(k, 0.0) > 0}


def profile_split(
    dataset: Any,
    split: str = "test",
    *,
    limit: int | None = None,
    variants: Sequence[str] = ("masked", "full"),
    masked_params: Mapping[str, Any] | None = None,
    full_params: Mapping[str, Any] | None = None,
    verifier: str | None = None,
    verifier_params: Mapping[str, Any] | None = None,
    min_visib_fract: float = 0.0,
    progress: bool = False,
) -> Profile:
    """Run the variants on the first ``limit`` target images of ``split`` and time every stage.

    Args:
        dataset: a :class:`posekit.datasets.BopDataset` or its folder.
        variants: any of "masked" (oracle masks) and "full".
        masked_params, full_params: parameter overrides of ``ppf-masked`` / ``ppf-full``.
        verifier: a verifier plugin name run after ``ppf-masked`` (e.g. "featurepoint"), or None;
            ``verifier_params`` its parameter overrides.
        min_visib_fract: the oracle detector's visibility floor.
    """
    import torch

    from posekit.datasets import BopDataset
    from posekit.manager import get_plugin
    from posekit.pipeline import image_targets
    from posekit.results import ResultRow

    from . import estimator
    from .estimator import PPFFull, PPFMasked

    ds = dataset if isinstance(dataset, BopDataset) else BopDataset(Path(dataset))
    sp = ds.split(split)
    keys = sp.target_keys()[:limit] if limit else sp.target_keys()
    targets = image_targets(sp)
    models_all = sp.models
    out = Profile(ds.name, threads=torch.get_num_threads())
    oracle = get_plugin("detector", "oracle", min_visib_fract=min_visib_fract)
    oracle.setup(sp)
    resolver = None
    if verifier and verifier != "none":
        resolver = get_plugin("verifier", verifier, **dict(verifier_params or {}))
    if resolver is not None:
        resolver.setup(sp)
    estimators = {}
    if "masked" in variants:
        estimators["masked"] = PPFMasked(**dict(masked_params or {}))
    if "full" in variants:
        estimators["full"] = PPFFull(**dict(full_params or {}))
    for est in estimators.values():
        est.setup(sp)  # model descriptions built (or loaded) before any clock runs
    for name in estimators:
        out.images[name], out.rows[name] = [], []
    for i, key in enumerate(keys):
        frame = sp.frame(*key)
        models = {o: models_all[o] for o in targets.get(key, sorted(models_all)) if o in models_all}
        for name, est in estimators.items():
            before = Counter(est.timings)
            r_before = Counter(resolver.timings) if resolver is not None and name == "masked" else None
            dets = None
            if name == "masked":
                dets = [d for d in oracle.detect(frame) if d.obj_id in models]
            t0 = estimator.CLOCK()
            hyps = est.estimate(frame, dets, models)
            if r_before is not None:
                hyps = resolver.verify(frame, hyps, models)
            seconds = estimator.CLOCK() - t0
            stages = _delta(est.timings, before)
            if r_before is not None:
                stages.update({f"verifier {k}": v for k, v in _delta(resolver.timings, r_before).items()})
            n = len(dets) if dets is not None else len(models)
            out.images[name].append(ImageProfile(key, n, seconds, stages))
            out.rows[name] += [ResultRow(key[0], key[1], h.obj_id, h.score, h.pose.R, h.pose.t, seconds)
                               for h in hyps]
        if progress:
            done = ", ".join(f"{n} {out.images[n][-1].seconds:.2f} s" for n in estimators)
            print(f"[{i + 1}/{len(keys)}] scene {key[0]} image {key[1]}: {done}", flush=True)
    return out


def _spread(values: Sequence[float]) -> str:
    if not values:
        return "-"
    v = sorted(values)
    p90 = v[min(len(v) - 1, int(round(0.9 * (len(v) - 1))))]
    return (f"median {statistics.median(v):.3f}  p90 {p90:.3f}  max {v[-1]:.3f}  "
            f"min {v[0]:.3f}  (n={len(v)})")


def format_profile(profile: Profile, slowest: int = 5) -> str:
    """The per-stage table of every variant, the time spreads, and the ``slowest`` images with stage times."""
    variants = list(profile.images)
    stage_names = [s for s in STAGES + _VERIFIER_STAGES
                   if any(s in im.stages for v in variants for im in profile.images[v])]
    lines = [f"PPF profile: {profile.dataset}, {max(len(profile.images[v]) for v in variants)} images, "
             f"torch threads {profile.threads}", ""]
    head = f"{'stage':<18}" + "".join(f"{v + ' [s/img]':>16}{'share':>7}" for v in variants)
    lines += [head, "-" * len(head)]
    totals = {v: sum(im.seconds for im in profile.images[v]) for v in variants}
    n_img = {v: max(1, len(profile.images[v])) for v in variants}
    for s in stage_names + ["other"]:
        row = f"{s:<18}"
        for v in variants:
            if s == "other":
                t = totals[v] - sum(sum(im.stages.values()) for im in profile.images[v])
            else:
                t = sum(im.stages.get(s, 0.0) for im in profile.images[v])
            row += f"{t / n_img[v]:>16.4f}{100 * t / max(totals[v], 1e-12):>6.1f}%"
        lines.append(row)
    lines.append(f"{'total':<18}" + "".join(f"{totals[v] / n_img[v]:>16.4f}{'':>7}" for v in variants))
    if profile.threads > 1:
        lines.append("(stage seconds are summed over the searches running side by side, so 'other' can be "
                     "negative; total is the wall time)")
    lines.append("")
    for v in variants:
        ims = profile.images[v]
        per_inst = [im.seconds / im.instances for im in ims if im.instances]
        lines.append(f"{v}: per image    {_spread([im.seconds for im in ims])}")
        lines.append(f"{v}: per instance {_spread(per_inst)}")
    for v in variants:
        ims = sorted(profile.images[v], key=lambda im: -im.seconds)[:slowest]
        if not ims:
            continue
        shown = [s for s in stage_names if any(s in im.stages for im in ims)]
        lines += ["", f"{v}: the {len(ims)} slowest images (seconds)"]
        head = f"{'scene/im':<10}{'inst':>5}{'total':>8}" + "".join(f"{s.replace('verifier ', 'v.')[:9]:>10}" for s in shown)
        lines += [head]
        for im in ims:
            lines.append(f"{im.key[0]:>4}/{im.key[1]:<5}{im.instances:>5}{im.seconds:>8.3f}"
                         + "".join(f"{im.stages.get(s, 0.0):>10.3f}" for s in shown))
    return "\n".join(lines)


def _evaluate(dataset: Any, split: str, profile: Profile, limit: int | None) -> dict[str, float]:
    from posekit.datasets import BopDataset
    from posekit.metrics import evaluate

    ds = dataset if isinstance(dataset, BopDataset) else BopDataset(Path(dataset))
    keys = ds.split(split).target_keys()[:limit] if limit else None
    return {v: evaluate(ds, split, rows, progress=False, keys=keys).ar for v, rows in profile.rows.items()}


def _params(items: Sequence[str]) -> dict[str, Any]:
    import json

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--param {item!r}: write KEY=VALUE, e.g. ref_stride=10")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: ``python -m posekit.plugins.pose.ppf.profile --dataset DIR``."""
    ap = argparse.ArgumentParser(prog="python -m posekit.plugins.pose.ppf.profile", description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True, help="BOP dataset folder")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, default=None, help="first N target images")
    ap.add_argument("--variants", default="masked,full", help="masked, full or both (comma-separated)")
    ap.add_argument("--masked-param", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--full-param", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--verifier", default=None, help="verifier after ppf-masked, e.g. featurepoint")
    ap.add_argument("--verifier-param", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--ar", action="store_true", help="also evaluate AR (BOP19) of each variant")
    ap.add_argument("--slowest", type=int, default=5)
    ap.add_argument("--csv", default=None, help="also write each variant's results to CSV{variant}.csv (BOP format)")
    ap.add_argument("--cpu-time", action="store_true",
                    help="time stages and images in CPU seconds of this process (robust on a busy machine)")
    args = ap.parse_args(argv)
    if args.cpu_time:
        from posekit.plugins.verifiers import featurepoint

        from . import estimator

        estimator.CLOCK = featurepoint.CLOCK = time.process_time
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = set(variants) - {"masked", "full"}
    if unknown:
        raise SystemExit(f"--variants: unknown {sorted(unknown)}; use masked and/or full")
    prof = profile_split(args.dataset, args.split, limit=args.limit, variants=variants,
                         masked_params=_params(args.masked_param), full_params=_params(args.full_param),
                         verifier=args.verifier, verifier_params=_params(args.verifier_param), progress=True)
    print(format_profile(prof, args.slowest))
    if args.csv:
        from posekit.results import write_results

        for v, rows in prof.rows.items():
            write_results(f"{args.csv}{v}.csv", rows)
    if args.ar:
        for v, ar in _evaluate(args.dataset, args.split, prof, args.limit).items():
            print(f"AR {v}: {ar:.4f}")


if __name__ == "__main__":
    main()
