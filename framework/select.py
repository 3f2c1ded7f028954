"""Automatic selection of the detector and training set per dataset, as the paper did.

Every detector x training set candidate is trained (or taken from the model
store when one trained with the same setting is there), scored on the
dataset's validation images by mask mAP@0.5 (or, with ``by="ar"``, by the AR
of the whole combination with ``ppf-masked``), and the best is written to
registry.toml with every candidate's score and the provenance. A pinned entry
is left as the user wrote it.

With ``race_epochs`` (``posekit select --race N``) the selection is a race, a
successive halving with one cut: every candidate trains its first N epochs (of
the same schedule), all are scored on validation at that equal budget, and only
each dataset's leader trains on to the end. The losers' remaining epochs, most
of the training time, are saved; the registry records every candidate's race
score and the winner's final one.
"""
from __future__ import annotations

import datetime
import json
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
    race_epochs: int | None = None  # scored after this many epochs (a race); None: fully trained
    final_map50: float | None = None  # the race winner's mask mAP@0.5 once trained to the end
    final_box_map50: float | None = None

    def as_record(self) -> dict[str, Any]:
        rec: dict[str, Any] = {"detector": self.detector, "trainset": self.trainset,
                               "map50": round(self.map50, 4), "box_map50": round(self.box_map50, 4),
                               "scored_on": self.scored_on, "model": self.model}
        if self.ar is not None:
            rec["ar"] = round(self.ar, 4)
        if self.race_epochs is not None:
            rec["race_epochs"] = self.race_epochs
        if self.final_map50 is not None:
            rec["final_map50"] = round(self.final_map50, 4)
            rec["final_box_map50"] = round(self.final_box_map50 or 0.0, 4)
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
            at = f" after {c.race_epochs} epoch{'s' if c.race_epochs != 1 else ''}" if c.race_epochs else ""
            final = f"; trained to the end: {c.final_map50:.3f}" if c.final_map50 is not None else ""
            out.append(f" {mark} {c.detector:<11} {c.trainset:<13} mask mAP@0.5 {c.map50:.3f}  box {c.box_map50:.3f}"
                       f"{ar}  ({how}, scored on {c.scored_on}{at}{final})")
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
               store: str | None, stop_after: int | None = None, fresh: bool = False
               ) -> tuple[str, str, str, float, float]:
    """One candidate's training in a worker process (one CPU thread); returns what the parent reports.

    ``stop_after``: only that many epochs (a race's first leg), see :func:`train_detector`; the
    partial model is then scored on validation here, in the worker, and its race.json written.
    ``fresh``: ignore a checkpoint already in the model folder.
    """
    import os
    import sys

    os.environ["OMP_NUM_THREADS"] = "1"
    from .training import ModelStore, TrainConfig, train_detector

    config = TrainConfig.preset(setting, det, ts, device=device, **{"threads": 1, **overrides})
    dataset = BopDataset(root)
    name = dataset.name

    def echo(message: str) -> None:
        print(f"[{name} {det}/{ts}] {message}", file=sys.stderr, flush=True)

    trained = train_detector(dataset, config, store=ModelStore(store), progress=False, echo=echo,
                             stop_after=stop_after, resume=not fresh)
    if stop_after is not None:
        mask, box, scored_on = _race_score(dataset, det, Path(trained.path), progress=False)
        (Path(trained.path) / RACE_FILE).write_text(json.dumps({
            "digest": config.digest(), "epochs": stop_after, "map50": round(mask, 6), "box_map50": round(box, 6),
            "scored_on": scored_on, "date": datetime.datetime.now().isoformat(timespec="seconds")}, indent=2))
        echo(f"race: mask mAP@0.5 {mask:.3f} (box {box:.3f}) on the {scored_on} after {stop_after} epoch(s)")
    return name, det, ts, float(trained.meta.get("val_map50", -1)), float(trained.meta.get("train_seconds", 0))


#: Relative cost of one training epoch per detector (measured on CPU, quick setting: RetinaMask's
#: dense head and focal loss over every anchor, ~35-44 s an epoch against ~26-30 s for Mask R-CNN).
_EPOCH_COST = {"retinamask": 1.35, "maskrcnn": 1.0}


def _run_jobs(jobs_list: Sequence[tuple[str, str, str, int | None, bool]], *, setting: str, device: str,
              overrides: dict[str, Any], store: str | None, jobs: int, desc: str, progress: bool,
              echo: Callable[[str], None]) -> list[tuple[str, str, str]]:
    """Train each (root, detector, trainset, stop_after, fresh), ``jobs`` at a time; returns (dataset, det, ts)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    def report(name, det, ts, val_map, seconds, stop_after):
        what = f"first {stop_after} epoch{'s' if stop_after != 1 else ''} of " if stop_after else ""
        echo(f"trained {what}{det}/{ts} on {name}: held-out mAP@0.5 {val_map:.3f} in {seconds:.0f} s")

    done = []
    if not jobs_list:
        return done
    if jobs <= 1:
        for root, det, ts, stop_after, fresh in tqdm(jobs_list, desc=desc, unit="model", disable=not progress):
            name, det, ts, val_map, seconds = _train_job(root, det, ts, setting, device, overrides, store, stop_after,
                                                         fresh)
            report(name, det, ts, val_map, seconds, stop_after)
            done.append((name, det, ts))
        return done
    ctx = multiprocessing.get_context("spawn")
    # Longest first (RetinaMask's epochs cost more), so no worker idles at the end while another
    # still trains a long job started last; stable, so equal jobs keep their order.
    order = sorted(jobs_list, key=lambda job: -_EPOCH_COST.get(job[1], 1.0))
    with ProcessPoolExecutor(max_workers=max(1, min(jobs, len(jobs_list))), mp_context=ctx) as pool:
        futures = {pool.submit(_train_job, root, det, ts, setting, device, overrides, store, stop_after, fresh):
                   stop_after for root, det, ts, stop_after, fresh in order}
        bar = tqdm(as_completed(futures), total=len(futures), desc=f"{desc}, {jobs} at a time", unit="model",
                   disable=not progress)
        for fut in bar:
            name, det, ts, val_map, seconds = fut.result()
            report(name, det, ts, val_map, seconds, futures[fut])
            done.append((name, det, ts))
    return done


RACE_FILE = "race.json"


def _config(setting: str, det: str, ts: str, device: str, overrides: dict[str, Any] | None):
    from .training import TrainConfig

    return TrainConfig.preset(setting, det, ts, device=device, **(overrides or {}))


def _race_record(folder: Path, digest: str, epochs: int) -> dict[str, Any] | None:
    """The candidate's race score in ``folder`` when it was raced with these settings for ``epochs``."""
    try:
        rec = json.loads((folder / RACE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if rec.get("digest") == digest and rec.get("epochs") == epochs else None


def _complete(folder: Path, digest: str) -> bool:
    """``folder`` holds a model trained to the end with the settings of ``digest``."""
    from .training import TrainConfig
    from .training.store import META_FILE

    try:
        meta = json.loads((folder / META_FILE).read_text(encoding="utf-8"))
        same = TrainConfig.from_dict(meta["config"]).digest() == digest
    except (OSError, ValueError, KeyError, TypeError, PosekitError):
        return False
    return same and bool(meta.get("complete", True))


def _race_score(dataset: BopDataset, det: str, folder: Path, progress: bool) -> tuple[float, float, str]:
    """(mask, box) mAP@0.5 and where: the val split, else the held-out cut-paste images."""
    from .training.store import load_meta

    val = _val_split(dataset)
    if val is not None:
        mask, box = _score_detector(dataset, val, det, folder, progress)
        return mask, box, f"{val} split"
    meta = load_meta(folder)
    return float(meta.get("val_map50", -1.0)), float(meta.get("val_box_map50", -1.0)), "held-out cut-paste images"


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
    race_epochs: int | None = None,
) -> list[tuple[str, str, str]]:
    """Train every (dataset, detector, training set) not yet in the model store, ``jobs`` at a time.

    With ``jobs`` > 1 each training runs in its own process with one CPU
    thread: on a small machine, N one-thread trainings side by side train
    faster than one training with N threads (measured here: 11.8 vs 8.4 images
    per second for two). ``jobs`` = 1 trains here, one after the other.
    :func:`select` then finds them in the store. Returns the (dataset,
    detector, trainset) trained.

    ``race_epochs``: race the candidates (see the module's docstring): all
    train that many epochs and are scored on validation (the score is kept in
    the model folder's race.json); then each dataset's leader trains on to the
    end. Candidates raced before with the same settings are not trained again.
    """
    from .training import ModelStore

    model_store = ModelStore(store)
    overrides = dict(train_overrides or {})
    cands = []
    for root in roots:
        dataset = BopDataset(root)
        for det in detectors:
            for ts in trainsets:
                if ts == "cutpaste+pbr" and not dataset.has_split("train_pbr"):
                    continue
                cands.append((str(root), dataset, det, ts))
    if race_epochs is None:
        todo = [(root, det, ts, None, retrain) for root, dataset, det, ts in cands
                if retrain or not _in_store(model_store, dataset.name, det, ts, setting, train_overrides)]
        return _run_jobs(todo, setting=setting, device=device, overrides=overrides, store=store, jobs=jobs,
                         desc=f"training {len(todo)} detectors", progress=progress, echo=echo)
    if race_epochs < 1:
        raise PosekitError(f"--race must be at least 1 epoch, got {race_epochs}")
    digest = {(det, ts): _config(setting, det, ts, device, overrides).digest() for _, _, det, ts in cands}
    folder = {(ds.name, det, ts): model_store.entry_dir(ds.name, det, ts) for _, ds, det, ts in cands}
    unraced = [(root, ds, det, ts) for root, ds, det, ts in cands
               if retrain or _race_record(folder[ds.name, det, ts], digest[det, ts], race_epochs) is None]
    done = _run_jobs([(root, det, ts, race_epochs, retrain) for root, _, det, ts in unraced], setting=setting, device=device,
                     overrides=overrides, store=store, jobs=jobs,
                     desc=f"race: first {race_epochs} epoch(s) of {len(unraced)} detectors", progress=progress,
                     echo=echo)
    leaders = []
    for root in dict.fromkeys(root for root, _, _, _ in cands):
        mine = [(ds, det, ts) for r, ds, det, ts in cands if r == root]
        ds, det, ts = max(mine, key=lambda c: _race_key(_race_record(folder[c[0].name, c[1], c[2]],
                                                                      digest[c[1], c[2]], race_epochs)))
        if retrain or not _complete(folder[ds.name, det, ts], digest[det, ts]):
            leaders.append((root, det, ts, None, False))
    done += _run_jobs(leaders, setting=setting, device=device, overrides=overrides, store=store, jobs=jobs,
                      desc=f"race winners: {len(leaders)} detectors trained to the end", progress=progress, echo=echo)
    return done


def _race_key(rec: dict[str, Any] | None) -> tuple[float, float]:
    return (-1.0, -1.0) if rec is None else (float(rec["map50"]), float(rec["box_map50"]))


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
    race_epochs: int | None = None,
) -> Selection:
    """Train/reuse and score every candidate; write the winner to the registry (unless pinned).

    ``jobs`` > 1 trains the missing candidates side by side first (see
    :func:`train_candidates`). ``race_epochs``: choose by a race (see the
    module's docstring) instead of training every candidate to the end.
    """
    from tqdm import tqdm

    from .training import ModelStore, TrainConfig, train_detector

    if by not in ("map", "ar"):
        raise PosekitError(f"--by must be 'map' or 'ar', got {by!r}")
    if race_epochs is not None and by == "ar":
        raise PosekitError("--race scores the candidates by mask mAP@0.5 after the race's epochs; "
                           "use it without --by ar")
    dataset = BopDataset(root)
    registry = Registry.load(registry_path)
    result = Selection(dataset.name)
    current = registry.entry(dataset.name)
    if current is not None and current.pinned:
        result.pinned = True
        return result
    model_store = ModelStore(store)
    fresh: set[tuple[str, str]] = set()
    if race_epochs is not None:
        return _select_by_race(dataset, registry, result, detectors=detectors, trainsets=trainsets, setting=setting,
                               retrain=retrain, store=store, device=device, progress=progress, echo=echo,
                               train_overrides=train_overrides, jobs=jobs, race_epochs=race_epochs)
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
    return _write(registry, result, setting,
                  "AR on validation (ppf-masked)" if by == "ar" else "mask mAP@0.5 on validation")


def _select_by_race(dataset: BopDataset, registry: Registry, result: Selection, *, detectors, trainsets, setting,
                    retrain, store, device, progress, echo, train_overrides, jobs, race_epochs) -> Selection:
    """:func:`select` with ``race_epochs``: race, read every race score, score the winner once finished."""
    from .training import ModelStore

    fresh = {(d, t) for _, d, t in train_candidates(
        [dataset.root], detectors=detectors, trainsets=trainsets, setting=setting, jobs=jobs, retrain=retrain,
        store=store, device=device, train_overrides=train_overrides, progress=progress, echo=echo,
        race_epochs=race_epochs)}
    model_store = ModelStore(store)
    result.verifier = choose_verifier(dataset)
    for det in detectors:
        for ts in trainsets:
            if ts == "cutpaste+pbr" and not dataset.has_split("train_pbr"):
                echo(f"{dataset.name}: no train_pbr split, skipping {det}/{ts}")
                continue
            folder = model_store.entry_dir(dataset.name, det, ts)
            rec = _race_record(folder, _config(setting, det, ts, device, train_overrides).digest(), race_epochs)
            if rec is None:  # pragma: no cover - train_candidates wrote it or raised
                raise PosekitError(f"{folder}: no race score after training; run select again with --retrain")
            result.candidates.append(Candidate(det, ts, float(rec["map50"]), float(rec["box_map50"]),
                                               scored_on=str(rec["scored_on"]), model=str(folder),
                                               trained=(det, ts) in fresh, race_epochs=race_epochs))
    if not result.candidates:
        raise PosekitError(f"{dataset.root}: no candidate could be trained (detectors {list(detectors)}, "
                           f"training sets {list(trainsets)})")
    result.winner = win = max(result.candidates, key=lambda c: (c.map50, c.box_map50))
    win.final_map50, win.final_box_map50, _ = _race_score(dataset, win.detector, Path(win.model), progress)
    return _write(registry, result, setting,
                  f"mask mAP@0.5 on validation after {race_epochs} epoch(s) of every candidate (a race); "
                  "the winner then trained to the end")


def _write(registry: Registry, result: Selection, setting: str, selected_by: str) -> Selection:
    """Write ``result``'s winner, every candidate's score and the provenance to the registry."""
    combo = Combination(result.winner.detector, "ppf-masked", result.verifier, trainset=result.winner.trainset)
    provenance = {
        "posekit_version": __version__,
        "date": datetime.date.today().isoformat(),
        "selected_by": selected_by,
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
    result.written = registry.set_entry(result.dataset, DatasetEntry(combo, False, records, provenance))
    if result.written:
        registry.save()
    return result
