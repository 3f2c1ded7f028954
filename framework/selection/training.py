"""Selection's detector tasks: train a candidate (or reuse the model store's), then score it on validation.

A :class:`DetectorJob` is one task of the candidate loop, run by any executor
(:meth:`posekit.executors.Executor.map`): :func:`detector_task` trains a trainable
detector into its model store folder, or finds it there trained with the same
settings, then scores its mask mAP@0.5 on the validation split (on the held-out
cut-and-paste images when the dataset has none). A non-trainable detector is only
scored. Training writes a checkpoint every epoch and resumes from it, so a task
lost with its worker and run again on a fresh one goes on from the last finished
epoch.

In a race (``stop_after``) the task trains the first N epochs of the schedule
and records the score in the model folder's ``race.json``; a later task without
``stop_after`` trains the same folder on to the end.
"""
from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..datasets import BopDataset
from ..errors import PosekitError
from .race import RACE_FILE, race_record, write_race_record
from .scoring import log_to_stderr, score_detector, val_split

__all__ = ["DetectorJob", "detector_task", "train_config", "is_complete", "job_cost", "clear_training"]


@dataclass(frozen=True)
class DetectorJob:
    """One detector candidate's task.

    Attributes:
        root: the dataset folder.
        detector: the detector plugin; trainset: its training set (None: not trainable).
        params: the detector's parameters (for scoring it).
        setting: "quick" or "full"; overrides: TrainConfig fields changed from the setting.
        device: torch device of the training.
        store: the model store folder ("" = $POSEKIT_STORE or the default).
        stop_after: train only this many epochs (a race's first leg); None: to the end.
        quiet: no progress lines.
    """

    root: str
    detector: str
    trainset: str | None = None
    params: Mapping[str, Any] = field(default_factory=dict)
    setting: str = "full"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    device: str = "cpu"
    store: str = ""
    stop_after: int | None = None
    quiet: bool = False


def train_config(job: DetectorJob):
    """The TrainConfig of a trainable job."""
    from ..training import TrainConfig

    return TrainConfig.preset(job.setting, job.detector, job.trainset, device=job.device, **dict(job.overrides))


def is_complete(folder: Path, digest: str) -> bool:
    """``folder`` holds a model trained to the end with the settings of ``digest``."""
    from ..training import TrainConfig
    from ..training.store import MODEL_FILES, META_FILE

    try:
        meta = json.loads((folder / META_FILE).read_text(encoding="utf-8"))
        same = TrainConfig.from_dict(meta["config"]).digest() == digest
    except (OSError, ValueError, KeyError, TypeError, PosekitError):
        return False
    return same and bool(meta.get("complete", True)) and all((folder / n).is_file() for n in MODEL_FILES)


def _int8_decided(folder: Path) -> bool:
    """``folder``'s model has had its int8 heads made (:mod:`posekit.training.quantize`): kept, or dropped."""
    from ..training.quantize import int8_decided
    from ..training.store import ONNX_FILE, load_meta

    try:
        return int8_decided(folder, load_meta(folder), ONNX_FILE)
    except (OSError, PosekitError):
        return False


def clear_training(folder: Path) -> None:
    """Forget a candidate's model, checkpoint and race score (``--retrain``), so its next task trains afresh.

    The task writes a new checkpoint every epoch: a retry after a lost worker resumes from it.
    """
    from ..training.store import META_FILE
    from ..training.train import CHECKPOINT_FILE

    for name in (META_FILE, CHECKPOINT_FILE, RACE_FILE):
        (folder / name).unlink(missing_ok=True)


def job_cost(job: DetectorJob) -> float:
    """Relative training time of a job (its architecture's epoch cost x epochs), for longest-first order."""
    if job.trainset is None:
        return 0.0
    from ..manager import get_trainable

    epochs = job.stop_after or train_config(job).epochs
    return get_trainable(job.detector).trainable.epoch_cost * epochs


def detector_task(state: Any, job: DetectorJob) -> dict[str, Any]:
    """Train (or reuse) and score one detector candidate; returns what the candidate loop records.

    Returns:
        {"map50", "box_map50", "scored_on", "model", "trained", "seconds"}, or {"skipped": why}
        when the detector cannot run on the dataset (no model, no detections file, no val split).
        ``state`` is unused (an executor task's per-worker state).
    """
    dataset = BopDataset(job.root)
    label = f"{job.detector}/{job.trainset}" if job.trainset else job.detector
    echo = log_to_stderr(f"{dataset.name} {label}", job.quiet)
    if job.trainset is None:
        return _score_only(dataset, job, echo)
    return _train_and_score(dataset, job, echo)


def _score_only(dataset: BopDataset, job: DetectorJob, echo) -> dict[str, Any]:
    val = val_split(dataset)
    if val is None:
        return {"skipped": "no validation split with ground truth to score it on"}
    try:
        mask, box = score_detector(dataset, val, job.detector, job.params)
    except PosekitError as exc:
        return {"skipped": f"cannot run on {dataset.name}/{val}: {exc}"}
    echo(f"mask mAP@0.5 {mask:.3f} (box {box:.3f}) on the {val} split")
    return {"map50": mask, "box_map50": box, "scored_on": f"{val} split", "model": "", "trained": False,
            "seconds": 0.0}


def _train_and_score(dataset: BopDataset, job: DetectorJob, echo) -> dict[str, Any]:
    from ..training import ModelStore, train_detector
    from ..training.store import load_meta

    config = train_config(job)
    store = ModelStore(job.store or None)
    folder = store.entry_dir(dataset.name, job.detector, job.trainset)
    digest = config.digest()
    if job.stop_after is not None:
        rec = race_record(folder, digest, job.stop_after)
        if rec is not None and (folder / "meta.json").is_file():
            return {"map50": rec["map50"], "box_map50": rec["box_map50"], "scored_on": rec["scored_on"],
                    "model": str(folder), "trained": False, "seconds": 0.0}
    trained, seconds = False, 0.0
    if job.stop_after is not None or not is_complete(folder, digest):
        t0 = time.perf_counter()
        train_detector(dataset, config, folder, store=store, save_to_store=False, progress=False, echo=echo,
                       stop_after=job.stop_after, resume=True)
        trained, seconds = True, time.perf_counter() - t0
    elif not _int8_decided(folder):  # trained before the int8 heads: a resume finds it finished and makes them
        train_detector(dataset, config, folder, store=store, save_to_store=False, progress=False, echo=echo,
                       resume=True)
    val = val_split(dataset)
    if val is not None:
        mask, box = score_detector(dataset, val, job.detector, {**dict(job.params), "model": str(folder)})
        scored_on = f"{val} split"
    else:  # no validation split (real BOP datasets without val): the held-out cut-paste images
        meta = load_meta(folder)
        mask, box = float(meta.get("val_map50", -1.0)), float(meta.get("val_box_map50", -1.0))
        scored_on = "held-out cut-paste images"
    if job.stop_after is not None:
        write_race_record(folder, digest, job.stop_after, mask, box, scored_on)
    what = f"after {job.stop_after} epoch(s)" if job.stop_after is not None else "trained to the end"
    echo(f"mask mAP@0.5 {mask:.3f} (box {box:.3f}) on the {scored_on} {what}")
    return {"map50": mask, "box_map50": box, "scored_on": scored_on, "model": str(folder), "trained": trained,
            "seconds": seconds}
