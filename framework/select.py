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

__all__ = ["Candidate", "Selection", "select", "choose_verifier"]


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
) -> Selection:
    """Train/reuse and score every candidate; write the winner to the registry (unless pinned)."""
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
    val = _val_split(dataset)
    result.verifier = choose_verifier(dataset)
    pairs = [(d, t) for d in detectors for t in trainsets]
    for det, ts in tqdm(pairs, desc=f"select on {dataset.name}", unit="candidate", disable=not progress):
        if ts == "cutpaste+pbr" and not dataset.has_split("train_pbr"):
            echo(f"{dataset.name}: no train_pbr split, skipping {det}/{ts}")
            continue
        cand = Candidate(det, ts)
        entry = model_store.find(dataset.name, det, ts)
        if entry is not None and not retrain and entry.meta.get("setting") in (setting, "custom" if train_overrides else setting):
            cand.model = str(entry.path)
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
