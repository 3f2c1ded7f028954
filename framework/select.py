"""Automatic selection of the detector and training set per dataset, as the paper did.

Every detector x training set candidate is trained (or taken from the model
store when one trained with the same setting is there), scored on the
dataset's validation images by mask mAP@0.5 (or, with ``by="ar"``, by the AR
of the whole combination with ``ppf-masked``), and the best is written to
registry.toml with every candidate's score and the provenance. A pinned entry
is left as the user wrote it.
"""
from __future__ import annotations

import datetime
import platform
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import __version__
from .datasets import BopDataset
from .errors import PosekitError
from .registry import Combination, DatasetEntry, Registry

__all__ = ["Candidate", "Selection", "select", "choose_verifier", "train_candidates"]


@dataclass
class Candidate:
    detector: str
    trainset: str
    map50: float = -1.0  # mask mAP@0.5 on the validation images
    box_map50: float = -1.0
    ar: float | None = None
    scored_on: str = ""
    model: str = ""
    trained: bool = False  # False: reused from the model store

    def as_record(self) -> dict[str, Any]:
        rec: dict[str, Any] = {"detector": self.detector, "trainset": self.trainset,
                               "map50": round(self.map50, 4), "box_map50": round(self.box_map50, 4),
                               "scored_on": self.scored_on, "model": self.model}
        if self.ar is not None:
            rec["ar"] = round(self.ar, 4)
        return rec


@dataclass
class Selection:
    dataset: str
    candidates: list[Candidate] = field(default_factory=list)
    winner: Candidate | None = None
    verifier: str = "none"
    written: bool = False
    pinned: bool = False

    def lines(self) -> list[str]:
        out = [f"{self.dataset}: {len(self.candidates)} candidates"]
        for c in self.candidates:
            ar = f"  AR {c.ar:.3f}" if c.ar is not None else ""
            mark = "*" if c is self.winner else " "
            how = "trained" if c.trained else "from store"
            out.append(f" {mark} {c.detector:<11} {c.trainset:<13} mask mAP@0.5 {c.map50:.3f}  box {c.box_map50:.3f}"
                       f"{ar}  ({how}, scored on {c.scored_on})")
        if self.pinned:
            out.append("  registry entry is pinned: left unchanged")
        elif self.winner is not None:
            out.append(f"  -> {self.winner.detector} / {self.winner.trainset} + ppf-masked + {self.verifier}"
                       f"{' (written to registry)' if self.written else ''}")
        return out


def choose_verifier(dataset: BopDataset) -> str:
    """``featurepoint`` where a textured object's shape has symmetries its texture breaks, else ``none``.

    That is when the geometric (shape-only) symmetries list more poses than the
    evaluation's texture-aware ones: the case the paper's resolver is for (YCB-V).
    """
    from .manager import list_plugins

    if "featurepoint" not in {r.name for r in list_plugins("verifier")}:
        return "none"
    for model in dataset.models().values():
        geo = model.geometric_symmetries
        if geo is not None and len(geo) > len(model.symmetries) and model.mesh.is_textured:
            return "featurepoint"
    return "none"


def _val_split(dataset: BopDataset) -> str | None:
    for name in ("val", "validation"):
        if dataset.has_split(name) and dataset.split(name).targets():
            return name
    return None


def _score_detector(dataset: BopDataset, split_name: str, detector: str, model_dir: Path,
                    progress: bool) -> tuple[float, float]:
    """(mask, box) mAP@0.5 of a trained detector on the split's GT."""
    from tqdm import tqdm

    from .manager import get_plugin
    from .metrics.detection import split_detection_map

    split = dataset.split(split_name)
    det = get_plugin("detector", detector, model=str(model_dir))
    det.setup(split)
    keys = split.image_keys()
    preds = {k: det.detect(split.frame(*k)) for k in tqdm(keys, desc=f"score {detector} on {split_name}",
                                                          unit="img", leave=False, disable=not progress)}
    scores = split_detection_map(split, preds)
    return scores.mask_map50, scores.box_map50


def _score_ar(dataset: BopDataset, split_name: str, cand: Candidate, verifier: str, out_dir: Path,
              progress: bool) -> float:
    from .metrics import evaluate
    from .pipeline import Pipeline, run_split
    from .results import read_results

    combo = Combination(cand.detector, "ppf-masked", verifier, params={"detector": {"model": cand.model}})
    csv = out_dir / f"select-{cand.detector}-{cand.trainset.replace('+', 'p')}_{dataset.name}-{split_name}.csv"
    run_split(dataset, split_name, Pipeline(combo), csv, progress=progress)
    return evaluate(dataset, split_name, read_results(csv), progress=progress).ar


def _in_store(model_store, dataset_name: str, det: str, ts: str, setting: str, overrides: dict | None) -> bool:
    entry = model_store.find(dataset_name, det, ts)
    return entry is not None and entry.meta.get("setting") in (setting, "custom" if overrides else setting)


def _train_job(root: str, det: str, ts: str, setting: str, device: str, overrides: dict[str, Any],
               store: str | None) -> tuple[str, str, str, float, float]:
    """One candidate's training in a worker process (one CPU thread); returns what the parent reports."""
    import os
    import sys

    os.environ["OMP_NUM_THREADS"] = "1"
    from .training import ModelStore, TrainConfig, train_detector

    config = TrainConfig.preset(setting, det, ts, device=device, **{"threads": 1, **overrides})
    dataset = BopDataset(root)
    name = dataset.name

    def echo(message: str) -> None:
        print(f"[{name} {det}/{ts}] {message}", file=sys.stderr, flush=True)

    trained = train_detector(dataset, config, store=ModelStore(store), progress=False, echo=echo)
    return name, det, ts, float(trained.meta.get("val_map50", -1)), float(trained.meta.get("train_seconds", 0))


def train_candidates(
    roots: Sequence[str | Path],
    *,
    detectors: Sequence[str] = ("maskrcnn", "retinamask"),
    trainsets: Sequence[str] = ("cutpaste", "cutpaste+pbr"),
    setting: str = "full",
    jobs: int = 2,
    retrain: bool = False,
    store: str | None = None,
    device: str = "cpu",
    train_overrides: dict[str, Any] | None = None,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> list[tuple[str, str, str]]:
    """Train every (dataset, detector, training set) not yet in the model store, ``jobs`` at a time.

    With ``jobs`` > 1 each training runs in its own process with one CPU
    thread: on a small machine, N one-thread trainings side by side train
    faster than one training with N threads (measured here: 11.8 vs 8.4 images
    per second for two). ``jobs`` = 1 trains here, one after the other.
    :func:`select` then finds them in the store. Returns the (dataset,
    detector, trainset) trained.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    from .training import ModelStore

    model_store = ModelStore(store)
    todo = []
    for root in roots:
        dataset = BopDataset(root)
        for det in detectors:
            for ts in trainsets:
                if ts == "cutpaste+pbr" and not dataset.has_split("train_pbr"):
                    continue
                if retrain or not _in_store(model_store, dataset.name, det, ts, setting, train_overrides):
                    todo.append((str(root), det, ts))
    if not todo:
        return []
    done = []
    if jobs <= 1:
        for root, det, ts in tqdm(todo, desc="training detectors", unit="model", disable=not progress):
            name, det, ts, val_map, seconds = _train_job(root, det, ts, setting, device, dict(train_overrides or {}),
                                                         store)
            echo(f"trained {det}/{ts} on {name}: held-out mAP@0.5 {val_map:.3f} in {seconds:.0f} s")
            done.append((name, det, ts))
        return done
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, min(jobs, len(todo))), mp_context=ctx) as pool:
        futures = [pool.submit(_train_job, root, det, ts, setting, device, dict(train_overrides or {}), store)
                   for root, det, ts in todo]
        bar = tqdm(as_completed(futures), total=len(futures), desc=f"training {len(todo)} detectors, {jobs} at a time",
                   unit="model", disable=not progress)
        for fut in bar:
            name, det, ts, val_map, seconds = fut.result()
            echo(f"trained {det}/{ts} on {name}: held-out mAP@0.5 {val_map:.3f} in {seconds:.0f} s")
            done.append((name, det, ts))
    return done


def select(
    root: str | Path,
    registry_path: str | Path,
    *,
    detectors: Sequence[str] = ("maskrcnn", "retinamask"),
    trainsets: Sequence[str] = ("cutpaste", "cutpaste+pbr"),
    setting: str = "full",
    by: str = "map",
    retrain: bool = False,
    store: str | None = None,
    device: str = "cpu",
    work_dir: str | Path = "results/select",
    progress: bool = True,
    echo: Callable[[str], None] = print,
    train_overrides: dict[str, Any] | None = None,
    jobs: int = 1,
) -> Selection:
    """Train/reuse and score every candidate; write the winner to the registry (unless pinned).

    ``jobs`` > 1 trains the missing candidates side by side first (see
    :func:`train_candidates`).
    """
    from tqdm import tqdm

    from .training import ModelStore, TrainConfig, train_detector

    if by not in ("map", "ar"):
        raise PosekitError(f"--by must be 'map' or 'ar', got {by!r}")
    dataset = BopDataset(root)
    registry = Registry.load(registry_path)
    result = Selection(dataset.name)
    current = registry.entry(dataset.name)
    if current is not None and current.pinned:
        result.pinned = True
        return result
    model_store = ModelStore(store)
    fresh: set[tuple[str, str]] = set()
    if jobs > 1:
        fresh = {(d, t) for _, d, t in train_candidates(
            [root], detectors=detectors, trainsets=trainsets, setting=setting, jobs=jobs, retrain=retrain,
            store=store, device=device, train_overrides=train_overrides, progress=progress, echo=echo)}
        retrain = False
    val = _val_split(dataset)
    result.verifier = choose_verifier(dataset)
    pairs = [(d, t) for d in detectors for t in trainsets]
    for det, ts in tqdm(pairs, desc=f"select on {dataset.name}", unit="candidate", disable=not progress):
        if ts == "cutpaste+pbr" and not dataset.has_split("train_pbr"):
            echo(f"{dataset.name}: no train_pbr split, skipping {det}/{ts}")
            continue
        cand = Candidate(det, ts)
        entry = model_store.find(dataset.name, det, ts)
        if entry is not None and not retrain and _in_store(model_store, dataset.name, det, ts, setting,
                                                           train_overrides):
            cand.model, cand.trained = str(entry.path), (det, ts) in fresh
        else:
            config = TrainConfig.preset(setting, det, ts, device=device, **(train_overrides or {}))
            trained = train_detector(dataset, config, store=model_store, progress=progress, echo=echo)
            cand.model, cand.trained = str(trained.path), True
        if val is not None:
            cand.map50, cand.box_map50 = _score_detector(dataset, val, det, Path(cand.model), progress)
            cand.scored_on = f"{val} split"
        else:  # no validation split (real BOP datasets without val): the held-out cut-paste images
            meta = model_store.find(dataset.name, det, ts).meta
            cand.map50 = float(meta.get("val_map50", -1.0))
            cand.box_map50 = float(meta.get("val_box_map50", -1.0))
            cand.scored_on = "held-out cut-paste images"
        if by == "ar":
            if val is None:
                raise PosekitError(f"{dataset.root}: --by ar needs a validation split with ground truth")
            cand.ar = _score_ar(dataset, val, cand, result.verifier, Path(work_dir), progress)
        result.candidates.append(cand)
    if not result.candidates:
        raise PosekitError(f"{dataset.root}: no candidate could be trained (detectors {list(detectors)}, "
                           f"training sets {list(trainsets)})")
    key = (lambda c: (c.ar, c.map50)) if by == "ar" else (lambda c: (c.map50, c.box_map50))
    result.winner = max(result.candidates, key=key)
    combo = Combination(result.winner.detector, "ppf-masked", result.verifier, trainset=result.winner.trainset)
    provenance = {
        "posekit_version": __version__,
        "date": datetime.date.today().isoformat(),
        "selected_by": "AR on validation (ppf-masked)" if by == "ar" else "mask mAP@0.5 on validation",
        "setting": setting,
        "python": platform.python_version(),
    }
    try:
        import torch
        import torchvision

        provenance["torch"], provenance["torchvision"] = torch.__version__, torchvision.__version__
    except ImportError:  # pragma: no cover
        pass
    records = tuple(c.as_record() for c in result.candidates)
    result.written = registry.set_entry(dataset.name, DatasetEntry(combo, False, records, provenance))
    if result.written:
        registry.save()
    return result
