"""Scoring on the validation split: a detector's mask mAP@0.5, and its combinations' AR and time per image.

:func:`score_combinations` is one selection task: for one detector candidate it
runs the detector and each pose plugin (and each pose variant: the plugin with
some parameters changed, ``--pose-variant``) once per validation image (through the
worker side of a run, :func:`posekit.pipeline.process_image`, so bad images and
invalid detections are handled as in ``posekit run``), then every verifier on the
same hypotheses. A combination's time per image is the sum of its three stages
measured on that image, so the verifiers share the detector's and pose stage's
work and their times still compare. Its AR is BOP 19's on the images scored.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..datasets import BopDataset
from .candidates import scored_poses, variant_label

__all__ = ["val_split", "score_detector", "ComboJob", "score_combinations", "log_to_stderr"]


def val_split(dataset: BopDataset) -> str | None:
    """The dataset's validation split with ground truth (``val``, ``validation``), or None."""
    for name in ("val", "validation"):
        if dataset.has_split(name) and dataset.split(name).targets():
            return name
    return None


def log_to_stderr(prefix: str, quiet: bool = False) -> Callable[[str], None]:
    """One-line progress of a task (in a worker or here), prefixed with what it works on."""
    def echo(message: str) -> None:
        if not quiet:
            print(f"[{prefix}] {message}", file=sys.stderr, flush=True)

    return echo


def score_detector(dataset: BopDataset, split_name: str, detector: str, params: Mapping[str, Any],
                   limit: int | None = None) -> tuple[float, float]:
    """(mask, box) mAP@0.5 of detector plugin ``detector`` built with ``params`` on the split's target images.

    Raises:
        PosekitError: the plugin cannot be built or set up on the split (a model or file it lacks).
    """
    from ..manager import get_plugin
    from ..metrics.detection import split_detection_map

    split = dataset.split(split_name)
    det = get_plugin("detector", detector, **dict(params))
    det.setup(split)
    keys = split.target_keys()[:limit] if limit else split.target_keys()
    scores = split_detection_map(split, {k: det.detect(split.frame(*k)) for k in keys},
                                 obj_ids=getattr(det, "obj_ids", None))  # a detector's own objects (train.objects)
    return scores.mask_map50, scores.box_map50


@dataclass(frozen=True)
class ComboJob:
    """One combination-scoring task: a detector with every pose plugin x verifier, on validation images.

    Attributes:
        root: the dataset folder; split: the validation split.
        detector: the detector plugin; detector_params: its parameters (a model folder for a trained one).
        label: the candidate's label (maskrcnn/cutpaste+pbr), for file names and messages.
        poses, verifiers: plugin names.
        pose_params, verifier_params: plugin name -> its parameters.
        pose_variants: (pose plugin, parameters) scored after the plain ``poses``: the plugin with
            ``pose_params`` overlaid by those parameters.
        limit: score the first N target images only (None: all).
        work_dir: where each combination's results CSV is written.
        quiet: no progress lines.
    """

    root: str
    split: str
    detector: str
    detector_params: Mapping[str, Any]
    label: str
    poses: tuple[str, ...]
    verifiers: tuple[str, ...]
    pose_params: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    verifier_params: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    pose_variants: tuple[tuple[str, Mapping[str, Any]], ...] = ()
    limit: int | None = None
    work_dir: str = "results/select"
    quiet: bool = False

    @property
    def specs(self) -> list[tuple[str, dict[str, Any]]]:
        """(pose plugin, variant parameters) to score, in order: each plain plugin ({}), then the variants."""
        return scored_poses(self.poses, self.pose_variants)


def score_combinations(state: Any, job: ComboJob) -> list[dict[str, Any]]:
    """Score every pose (and pose variant) x verifier with ``job``'s detector; one dict per combination.

    Each dict: pose, pose_params (a variant's parameters, {} for the plain plugin), verifier, ar,
    ar_vsd, ar_mssd, ar_mspd, time_per_image, stage_seconds {detector, pose, verifier} (means per
    image), images, skipped, results.
    ``state`` is unused (an executor task's per-worker state).
    """
    from ..manager import get_plugin

    dataset = BopDataset(job.root)
    split = dataset.split(job.split)
    echo = log_to_stderr(f"{dataset.name} {job.label}", job.quiet)
    verifiers = {v: get_plugin("verifier", v, **dict(job.verifier_params.get(v, {}))) for v in job.verifiers}
    for plugin in verifiers.values():
        plugin.setup(split)
    out = []
    for pose, variant in job.specs:
        scored = _score_pose(dataset, split, job, pose, variant, verifiers)
        for verifier, result in scored.items():
            echo(f"{variant_label(pose, variant)} + {verifier}: AR {result['ar']:.3f} at "
                 f"{result['time_per_image']:.2f} s per image on {result['images']} {job.split} images")
            out.append({"pose": pose, "pose_params": variant, "verifier": verifier, **result})
    return out


def _score_pose(dataset: BopDataset, split, job: ComboJob, pose: str, variant: Mapping[str, Any],
                verifiers: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The detector and ``pose`` (its parameters overlaid by ``variant``) once per image, then each verifier."""
    from ..pipeline import Pipeline, image_targets
    from ..registry import Combination

    combo = Combination(job.detector, pose, "none",
                        params={"detector": dict(job.detector_params),
                                "pose": {**job.pose_params.get(pose, {}), **variant}})
    pipeline = Pipeline(combo)
    pipeline.setup(split)
    targets = image_targets(split)
    keys = list(targets)[: job.limit] if job.limit else list(targets)
    split.check_depth_scale(keys)
    rows: dict[str, list] = {v: [] for v in verifiers}
    times: dict[str, list[dict[str, float]]] = {v: [] for v in verifiers}
    skipped = dict.fromkeys(verifiers, 0)
    done: dict[str, list[tuple[int, int]]] = {v: [] for v in verifiers}
    if keys:  # the first image once untimed: one-off loads (compiled kernels, the network's session, a
        _image(split, pipeline, keys[0], targets[keys[0]], verifiers)  # verifier's database) are no one's time
    for key in keys:
        result, verified = _image(split, pipeline, key, targets[key], verifiers)
        if result.skipped is not None:
            for v in verifiers:
                skipped[v] += 1
            continue
        base = {s: result.stage_seconds.get(s, 0.0) for s in ("detector", "pose")}
        for name, (hyps, seconds) in verified.items():
            if hyps is None:
                skipped[name] += 1
                continue
            stage = {**base, "verifier": seconds}
            total = sum(stage.values())
            rows[name] += _rows(key, hyps, total)
            times[name].append(stage)
            done[name].append(key)
    return {v: _summary(dataset, job, pose, variant, v, rows[v], times[v], done[v], skipped[v]) for v in verifiers}


def _image(split, pipeline, key: tuple[int, int], targets, verifiers: Mapping[str, Any]
           ) -> tuple[Any, dict[str, tuple[list | None, float]]]:
    """One image through the pipeline, then each verifier on its hypotheses: (result, name -> (hyps, seconds)).

    The verifiers do not run on a skipped image. Scoring runs the first image once more
    before the timed ones: without it the first combination scored took the process's
    one-off work in its first image (demo seed 0's lmo-like scored ppf-masked at 0.76 s
    per image on 3 validation images, 0.24 s with it, what its test images take).
    """
    from ..pipeline import process_image

    result = process_image(split, pipeline, key, targets, keep_hyps=True)
    if result.skipped is not None:
        return result, {}
    frame = split.frame(*key)
    models = {o: split.models[o] for o in targets if o in split.models}
    return result, {name: _verify(verifier, frame, result.hyps or [], models) for name, verifier in verifiers.items()}


def _verify(verifier, frame, hyps, models) -> tuple[list | None, float]:
    """The verifier's hypotheses and seconds; None when it raises or returns something else (image skipped)."""
    from ..types import PoseHypothesis

    t0 = time.perf_counter()
    try:
        out = verifier.verify(frame, hyps, models)
    except (KeyboardInterrupt, MemoryError):
        raise
    except Exception:  # noqa: BLE001 - one image must not end a selection (as in posekit run)
        return None, 0.0
    seconds = time.perf_counter() - t0
    if not isinstance(out, (list, tuple)) or not all(isinstance(h, PoseHypothesis) for h in out):
        return None, seconds
    return list(out), seconds


def _rows(key: tuple[int, int], hyps: Sequence, seconds: float) -> list:
    from ..results import ResultRow

    return [ResultRow(key[0], key[1], h.obj_id, h.score, h.pose.R, h.pose.t, seconds) for h in hyps]


def _summary(dataset: BopDataset, job: ComboJob, pose: str, variant: Mapping[str, Any], verifier: str, rows: list,
             times: list[dict[str, float]], keys: list[tuple[int, int]], skipped: int) -> dict[str, Any]:
    import re

    from ..metrics import evaluate
    from ..results import results_filename, write_results

    # BOP's file names allow letters, digits and "-" in the method: a variant's "[k=v,...]" becomes "-k-v-..."
    method = re.sub(r"[^A-Za-z0-9]+", "-", f"select-{job.label}-{variant_label(pose, variant)}-{verifier}".replace(
        "+", "p")).strip("-")
    csv = Path(job.work_dir) / results_filename(method, dataset.name, job.split)
    csv.parent.mkdir(parents=True, exist_ok=True)
    write_results(csv, rows)
    out: dict[str, Any] = {"images": len(keys), "skipped": skipped, "results": str(csv)}
    if not keys:
        return {**out, "ar": 0.0, "ar_vsd": 0.0, "ar_mssd": 0.0, "ar_mspd": 0.0, "time_per_image": -1.0,
                "stage_seconds": {}}
    scores = evaluate(dataset, job.split, rows, progress=False, keys=keys)
    stage = {s: sum(t[s] for t in times) / len(times) for s in ("detector", "pose", "verifier")}
    return {**out, "ar": scores.ar, "ar_vsd": scores.ar_vsd, "ar_mssd": scores.ar_mssd, "ar_mspd": scores.ar_mspd,
            "time_per_image": sum(stage.values()), "stage_seconds": stage}
