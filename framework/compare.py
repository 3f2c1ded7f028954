"""The paper's comparison: the selected hybrid against full-scene PPF voting, same images, one process.

For each dataset the registry's combination (the hybrid) and the baseline
(``ppf-full``, no detector) run on the same test images; both are evaluated
with the BOP 19 protocol; the result is the paper's Table 2 (AR per dataset,
the average, time per image) for this machine, as text, JSON, an
AR-against-time plot and pose overlays.
"""
from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .datasets import BopDataset
from .errors import PosekitError
from .executors import Executor
from .metrics import EvalResult, evaluate
from .metrics.evaluate import core_average
from .pipeline import NoDetectorError, Pipeline
from .registry import Combination, Registry
from .fileio import atomic_write
from .results import read_results, results_filename
from .runner import RunSummary, run_split, run_splits

__all__ = ["BASELINE", "Comparison", "MethodScores", "compare"]

#: The baseline of the paper: the same voting over the whole scene, no detector.
BASELINE = Combination(detector="none", pose="ppf-full", verifier="none")
_KEYS = ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "time_per_image")


@dataclass
class MethodScores:
    """One method's scores on one dataset, the results file, and the run's summary (None: not run here)."""

    combo: str
    result: EvalResult
    csv: Path
    summary: RunSummary | None = None

    def as_dict(self) -> dict[str, Any]:
        d = self.result.as_dict()
        out = {"combo": self.combo, **{k: d[k] for k in _KEYS}}
        if self.summary is not None:
            out["stage_seconds_per_image"] = self.summary.mean_stage_seconds()
            out["images_skipped"] = len(self.summary.skipped)
        return out


@dataclass
class Comparison:
    """Baseline and hybrid scores per dataset, and their averages."""

    datasets: dict[str, dict[str, MethodScores]] = field(default_factory=dict)
    n_images: dict[str, int] = field(default_factory=dict)

    @property
    def n_skipped(self) -> int:
        """Images skipped by the runs of this comparison, over all datasets and both methods."""
        return sum(len(m.summary.skipped) for methods in self.datasets.values() for m in methods.values()
                   if m.summary is not None)

    def average(self, method: str) -> EvalResult:
        return core_average({name: m[method].result for name, m in self.datasets.items()})

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"datasets": {}, "average": {}}
        for name, methods in self.datasets.items():
            out["datasets"][name] = {m: s.as_dict() for m, s in methods.items()}
            out["datasets"][name]["n_images"] = self.n_images[name]
        for method in ("baseline", "hybrid"):
            avg = self.average(method).as_dict()
            out["average"][method] = {k: avg[k] for k in _KEYS}
        b, h = out["average"]["baseline"], out["average"]["hybrid"]
        out["average"]["speedup"] = (b["time_per_image"] / h["time_per_image"]
                                     if h["time_per_image"] > 0 and b["time_per_image"] > 0 else None)
        return out

    def table(self) -> str:
        """The paper's Table 2 layout: one row per method, AR per dataset, average, time."""
        names = list(self.datasets)
        width = max(8, *(len(n) for n in names))
        head = f"{'method':<28}" + "".join(f"{n:>{width + 2}}" for n in names) + f"{'avg.':>9}{'time':>11}"
        lines = [head, "-" * len(head)]
        for method in ("baseline", "hybrid"):
            combo = self.datasets[names[0]][method].combo if len(names) == 1 else method
            label = f"{method}: {combo}" if len(names) == 1 else method
            row = f"{label:<28}" + "".join(f"{self.datasets[n][method].result.ar:>{width + 2}.3f}" for n in names)
            avg = self.average(method)
            row += f"{avg.ar:>9.3f}{avg.time_per_image:>10.3f}s"
            lines.append(row)
        if len(names) > 1:
            lines.append("")
            for n in names:
                lines.append(f"  {n}: baseline = {self.datasets[n]['baseline'].combo}, "
                             f"hybrid = {self.datasets[n]['hybrid'].combo}, {self.n_images[n]} test images")
        b, h = self.average("baseline"), self.average("hybrid")
        if h.time_per_image > 0:
            lines.append(f"hybrid vs baseline: AR {h.ar - b.ar:+.3f}, {b.time_per_image / h.time_per_image:.1f}x faster")
        return "\n".join(lines)


def compare(
    roots: Sequence[str | Path],
    out_dir: str | Path,
    *,
    registry: Registry,
    split: str = "test",
    limit: int | None = None,
    baseline_overrides: dict[str, dict[str, Any]] | None = None,
    hybrid_overrides: dict[str, dict[str, Any]] | None = None,
    progress: bool = True,
    executor: Executor | None = None,
    fresh: bool = False,
    echo: Callable[[str], None] | None = None,
    interleave: bool = True,
) -> Comparison:
    """Run and evaluate baseline and hybrid on each dataset's first ``limit`` test images.

    Every pipeline (both methods, every dataset) is built first, so that a bad
    parameter or a dataset without a detector stops before any work. ``executor``
    (default: this process) runs both methods, so their times per image are
    measured alike: ``interleave`` (the default) hands it their images image by
    image (baseline, hybrid, baseline, ...; :func:`~posekit.runner.run_splits`),
    so that a host that slows down or speeds up during the run moves both
    methods' times alike; False runs the baseline's images, then the hybrid's.
    ``echo`` gets one line per dataset naming the hybrid and where it came from.
    ``fresh`` starts every results file over.

    Raises:
        PosekitError: a limit < 1, a dataset whose registry entry names no detector, a bad parameter.
    """
    if limit is not None and limit < 1:
        raise PosekitError(f"limit {limit}: give a number of images >= 1 (or none for all)")
    out_dir = Path(out_dir)
    datasets = [BopDataset(root) for root in roots]
    planned = []
    for dataset in datasets:
        keys = dataset.split(split).target_keys()[:limit]
        combos = {"baseline": (BASELINE, baseline_overrides),
                  "hybrid": (registry.combination_for(dataset.name), hybrid_overrides)}
        pipelines = {}
        for method, (combo, overrides) in combos.items():
            try:
                pipelines[method] = Pipeline(combo, overrides)
            except NoDetectorError:
                raise PosekitError(f"no hybrid for dataset {dataset.name!r}: {registry.source_of(dataset.name)}; "
                                   f"choose one with `posekit select --dataset {dataset.root}`, or write its entry "
                                   f"in {registry.path} (detector = \"oracle\" runs on the ground-truth masks)"
                                   ) from None
        if echo is not None:
            hybrid = pipelines["hybrid"]
            where = registry.source_of(dataset.name) if registry.exists else "posekit's defaults"
            note = "; oracle gives the ground-truth masks" if hybrid.combination.detector == "oracle" else ""
            echo(f"{dataset.name}: hybrid {hybrid.label} (from {where}{note}), baseline {pipelines['baseline'].label}")
        planned.append((dataset, keys, pipelines))
    comp = Comparison()
    for dataset, keys, pipelines in planned:
        comp.datasets[dataset.name] = {}
        comp.n_images[dataset.name] = len(keys)
        csvs = {m: out_dir / results_filename(p.method, dataset.name, split) for m, p in pipelines.items()}
        if interleave:
            summaries = dict(zip(pipelines, run_splits(dataset, split, [(p, csvs[m]) for m, p in pipelines.items()],
                                                       keys=keys, progress=progress, executor=executor, fresh=fresh)))
        else:
            summaries = {m: run_split(dataset, split, p, csvs[m], keys=keys, progress=progress, executor=executor,
                                      fresh=fresh) for m, p in pipelines.items()}
        for method, pipeline in pipelines.items():
            csv, summary = csvs[method], summaries[method]
            if keys and summary.n_images + summary.n_resumed == 0:  # no AR or time to compare: say why
                first = summary.skipped[0] if summary.skipped else None
                why = f"; the first: {first.stage}: {first.error}" if first is not None else ""
                raise PosekitError(f"{method} {pipeline.label} on {dataset.name}: none of the {len(keys)} images "
                                   f"could be processed ({len(summary.skipped)} skipped{why}); see {csv}.run.json")
            result = evaluate(dataset, split, read_results(csv), progress=progress, keys=keys)
            comp.datasets[dataset.name][method] = MethodScores(pipeline.label, result, csv, summary)
    return comp


def write_json(comp: Comparison, path: str | Path) -> None:
    atomic_write(path, json.dumps(comp.as_dict(), indent=2) + "\n")


def plot_ar_vs_time(comp: Comparison, path: str | Path) -> Path:
    """AR against time per image (log scale): one arrow per dataset from baseline to hybrid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.2, 4.5), dpi=120)
    colors = plt.cm.tab10(np.linspace(0, 1, 10))
    for i, (name, methods) in enumerate(comp.datasets.items()):
        b, h = methods["baseline"].result, methods["hybrid"].result
        c = colors[i % 10]
        ax.annotate("", xy=(h.time_per_image, h.ar), xytext=(b.time_per_image, b.ar),
                    arrowprops={"arrowstyle": "->", "color": c, "lw": 1.2})
        ax.scatter([b.time_per_image], [b.ar], marker="o", color=c, s=30)
        ax.scatter([h.time_per_image], [h.ar], marker="*", color=c, s=90, label=name)
    for method, marker in (("baseline", "o"), ("hybrid", "*")):
        avg = comp.average(method)
        ax.scatter([avg.time_per_image], [avg.ar], marker=marker, color="black", s=140 if marker == "*" else 60,
                   label=f"{method} (average)")
    ax.set_xscale("log")
    # Plain seconds on the major and minor ticks (matplotlib's default "3x10^-1" minor labels run together).
    from matplotlib.ticker import FuncFormatter, LogLocator

    plain = FuncFormatter(lambda x, _: f"{x:g}")
    ax.xaxis.set_major_formatter(plain)
    ax.xaxis.set_minor_locator(LogLocator(base=10, subs=(2.0, 3.0, 5.0)))
    ax.xaxis.set_minor_formatter(plain)
    ax.set_xlabel("time per image [s] (log scale)")
    ax.set_ylabel("BOP average recall (AR)")
    ax.set_ylim(0, 1)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title("hybrid (stars) vs full-scene PPF voting (circles)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # never over a point
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def pose_overlays(comp: Comparison, roots: Sequence[str | Path], out_dir: str | Path, split: str = "test",
                  per_dataset: int = 2) -> list[Path]:
    """For a few images per dataset: baseline | hybrid estimates drawn as model outlines on the RGB."""
    import cv2

    from .metrics.evaluate import (
        _top_estimates,  # same selection as the evaluation: top inst_count per object
    )
    from .types import Pose
    from .viz import draw_pose, palette, tile

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for root in roots:
        dataset = BopDataset(root)
        sp = dataset.split(split)
        methods = comp.datasets[dataset.name]
        rows = {m: read_results(s.csv) for m, s in methods.items()}
        targets: dict[tuple[int, int], dict[int, int]] = {}
        for t in sp.targets():
            targets.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
        models = dataset.models()
        colors = palette(max(models) + 1)
        keys = sorted({(r.scene_id, r.im_id) for r in rows["hybrid"]}, key=sp.target_keys().index)[:per_dataset]
        for key in keys:
            frame = sp.frame(*key)
            panels, labels = [], []
            for method in ("baseline", "hybrid"):
                img = frame.rgb.copy()
                for obj_id, count in targets.get(key, {}).items():
                    mine = [r for r in rows[method] if (r.scene_id, r.im_id, r.obj_id) == (*key, obj_id)]
                    for r in _top_estimates(mine, count):
                        img = draw_pose(img, models[obj_id].mesh, Pose(r.R, r.t), frame.camera,
                                        color=tuple(int(c) for c in colors[obj_id]))
                panels.append(img)
                labels.append(f"{method}: {methods[method].combo}")
            picture = tile(panels, cols=2, labels=labels)
            path = out_dir / f"overlay_{dataset.name}_{key[0]:06d}_{key[1]:06d}.png"
            cv2.imwrite(str(path), picture[:, :, ::-1])
            paths.append(path)
    return paths
