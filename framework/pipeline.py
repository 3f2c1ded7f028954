"""The worker side of a run: a combination of plugins applied to one image.

:class:`Pipeline` builds the detector (when the pose estimator wants
detections), the pose estimator and the verifier of a
:class:`~posekit.registry.Combination`, checking every parameter against the
plugins' typed declarations, so that a bad value is an error before any work.
:func:`process_image` reads and processes one image and never raises for a bad
one: a frame that cannot be read (missing or corrupt file, no valid depth
pixel) or a plugin that raises or returns garbage is that image's
:class:`Skipped`; a detection with a mask of the wrong size, an unknown obj_id
or an empty mask is dropped and reported in :attr:`ImageResult.dropped`. Each
result carries the seconds of each stage (read, detector, pose, verifier).

This module is what a worker process needs; the driver side (journal, resume,
lock, summary: :mod:`posekit.runner`, :mod:`posekit.journal`) and the
executors (:mod:`posekit.executors`) build on it, never the other way round.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from collections import defaultdict
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from typing import Any

from .datasets import BopSplit
from .errors import PluginError, PosekitError
from .interfaces import Detector, PoseEstimator, Verifier
from .manager import get_plugin, get_record
from .registry import Combination
from .results import ResultRow
from .types import Detection, Frame, PoseHypothesis

__all__ = [
    "STAGES",
    "ImageResult",
    "NoDetectorError",
    "Pipeline",
    "Skipped",
    "StageError",
    "image_targets",
    "process_image",
]

#: The timed stages of one image, in order.
STAGES = ("read", "detector", "pose", "verifier")


class NoDetectorError(PluginError):
    """The pose estimator wants detections and the combination names no detector."""


def _reason_of(error: str) -> str:
    """The short reason of an error message: ``"FILE, line 3: malformed JSON: x"`` -> ``"malformed JSON"``.

    A leading part naming a file (it holds a path separator) is dropped, as is
    any detail after the next ``:`` or ``(``.
    """
    head, sep, rest = error.partition(": ")
    if sep and ("/" in head or os.sep in head):
        error = rest
    return error.split(":")[0].split(" (")[0].strip()


@dataclass
class Skipped:
    """An image the run could not process, or a detection it dropped.

    Attributes:
        key: (scene_id, im_id) of the image.
        stage: "read", "detector", "pose", "verifier" or "worker" (a distributed
            worker lost the image more often than the executor retries).
        error: what was wrong, naming the file where there is one.
        reason: short reason the summary counts by (derived from ``error`` when empty).
    """

    key: tuple[int, int]
    stage: str
    error: str
    reason: str = ""

    def __post_init__(self) -> None:
        self.reason = self.reason or _reason_of(self.error)


@dataclass
class ImageResult:
    """What processing one image gave: its rows, or why it was skipped.

    Attributes:
        key: (scene_id, im_id).
        rows: result rows (empty when skipped or nothing found).
        skipped: why the image was not processed, or None.
        dropped: detections left out (bad mask size, unknown object, empty mask).
        hyps: the hypotheses (only when asked for, for ``on_image``).
        seconds: processing time of the image (detector, pose and verifier; the
            ``time`` of its rows).
        stage_seconds: seconds per stage of :data:`STAGES` that ran, reading the frame included.
    """

    key: tuple[int, int]
    rows: list[ResultRow] = field(default_factory=list)
    skipped: Skipped | None = None
    dropped: list[Skipped] = field(default_factory=list)
    hyps: list[PoseHypothesis] | None = None
    seconds: float = 0.0
    stage_seconds: dict[str, float] = field(default_factory=dict)


class Pipeline:
    """A detector (optional), a pose estimator and a verifier, built from a combination.

    Building it builds every plugin, so that each parameter (the combination's
    and ``overrides``) is parsed and checked against its typed declaration here,
    before any setup or image.

    Raises:
        NoDetectorError: the pose estimator wants detections and the combination
            names no detector (``combination.detector == ""``).
        PluginError: an unknown plugin, a bad parameter, or detector parameters
            for a pose estimator that uses no detector.
    """

    def __init__(self, combination: Combination, overrides: dict[str, dict[str, Any]] | None = None) -> None:
        self.combination = combination
        params = {k: combination.params_for(k) for k in ("detector", "pose", "verifier")}
        #: The command line's parameter overrides per kind (distributed workers rebuild from them).
        self.overrides: dict[str, dict[str, Any]] = {k: dict(v) for k, v in (overrides or {}).items()}
        for kind, extra in self.overrides.items():
            params[kind].update(extra)
        self.pose: PoseEstimator = get_plugin("pose", combination.pose, **params["pose"])
        self.detector: Detector | None = None
        if getattr(self.pose, "wants_detections", True):
            if not combination.detector:
                raise NoDetectorError(f"pose plugin {combination.pose!r} needs detections and no detector is "
                                      "named; give one (--detector NAME, `posekit plugins --kind detector`)")
            detector_params = dict(params["detector"])
            if combination.trainset is not None and "trainset" not in detector_params:
                if "trainset" in get_record("detector", combination.detector).defaults:
                    detector_params["trainset"] = combination.trainset
            self.detector = get_plugin("detector", combination.detector, **detector_params)
        elif self.overrides.get("detector"):
            keys = ", ".join(f"detector.{k}" for k in self.overrides["detector"])
            raise PluginError(f"{keys} given, but pose plugin {combination.pose!r} uses no detector "
                              "(it votes over the whole scene)")
        self.verifier: Verifier = get_plugin("verifier", combination.verifier, **params["verifier"])

    @property
    def label(self) -> str:
        """Method name for results files (no underscores): the plugins, ``+``-joined."""
        if self.detector is None:
            parts = [self.combination.pose] + ([self.combination.verifier] if self.combination.verifier != "none" else [])
            return "+".join(parts).replace("_", "-")
        return self.combination.label().replace("_", "-")

    def resolved_params(self) -> dict[str, dict[str, Any]]:
        """Every parameter of every plugin that runs, defaults included, by kind."""
        return {kind: dict(plugin.params) for kind, plugin in self.plugins.items()}

    def changed_params(self) -> dict[str, dict[str, Any]]:
        """The parameters whose value is not the plugin's default, by kind (kinds without any left out)."""
        out: dict[str, dict[str, Any]] = {}
        for kind, plugin in self.plugins.items():
            defaults = get_record(kind, self.combination.plugin(kind)).defaults
            changed = {k: v for k, v in plugin.params.items() if k not in defaults or defaults[k] != v}
            if changed:
                out[kind] = changed
        return out

    @property
    def method(self) -> str:
        """:attr:`label`, plus ``-p`` and a short digest of :meth:`changed_params` when any differ from the
        defaults: runs with other parameters get other default file names."""
        changed = self.changed_params()
        if not changed:
            return self.label
        text = json.dumps(changed, sort_keys=True, default=str)
        return f"{self.label}-p{hashlib.sha256(text.encode()).hexdigest()[:6]}"

    def setup(self, split: BopSplit) -> None:
        for plugin in (self.detector, self.pose, self.verifier):
            if plugin is not None:
                plugin.setup(split)

    @property
    def plugins(self) -> dict[str, Detector | PoseEstimator | Verifier]:
        """The plugins by kind (no detector for a full-scene estimator)."""
        out = {"detector": self.detector, "pose": self.pose, "verifier": self.verifier}
        return {k: v for k, v in out.items() if v is not None}

    def run_image(
        self, frame: Frame, models: dict, known: Collection[int] | None = None
    ) -> tuple[list[PoseHypothesis], dict[str, float], list[tuple[str, str]]]:
        """Run the stages on one frame: hypotheses, per-stage seconds, the detections it dropped and why.

        A stage that raises is re-raised as ``StageError`` naming the stage.

        Args:
            frame: the image.
            models: the image's target objects by obj_id; detections of other
                objects of the dataset are left out silently (not targets).
            known: every obj_id of the dataset (default: those of ``models``); a
                detection of an id outside it is dropped as unknown.

        Returns:
            (hypotheses, per-stage seconds, (reason, message) per dropped detection).
        """
        times: dict[str, float] = {}
        detections: list[Detection] | None = None
        dropped: list[tuple[str, str]] = []
        if self.detector is not None:
            t0 = time.perf_counter()
            detections = _stage("detector", self.detector.detect, frame)
            # a detector may leave out entries it cannot use itself (precomputed: a bad RLE), saying why
            dropped = list(getattr(self.detector, "dropped", None) or [])
            detections, invalid = _valid_detections(detections, frame, models, set(known or models))
            dropped += invalid
            times["detector"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        hyps = _checked("pose", _stage("pose", self.pose.estimate, frame, detections, models))
        times["pose"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        hyps = _checked("verifier", _stage("verifier", self.verifier.verify, frame, hyps, models))
        times["verifier"] = time.perf_counter() - t0
        return hyps, times, dropped


def _checked(stage: str, hyps: Any) -> list[PoseHypothesis]:
    """``hyps`` if it is a list of PoseHypothesis; else the stage fails (StageError)."""
    if isinstance(hyps, (list, tuple)) and all(isinstance(h, PoseHypothesis) for h in hyps):
        return list(hyps)
    kinds = sorted({type(h).__name__ for h in hyps}) if isinstance(hyps, (list, tuple)) else [type(hyps).__name__]
    raise StageError(stage, TypeError(f"must return a list of PoseHypothesis, got {', '.join(kinds)}"))


def _valid_detections(
    detections: Any, frame: Frame, models: Collection[int], known: Collection[int]
) -> tuple[list[Detection], list[tuple[str, str]]]:
    """The detections to estimate, and (reason, message) per one dropped as invalid.

    Dropped: a mask of another size than the frame, an obj_id that is no object
    of the dataset, an empty mask. Detections of non-target objects are left
    out without a message. Anything but a list of Detection fails the stage.
    """
    if not isinstance(detections, (list, tuple)) or not all(isinstance(d, Detection) for d in detections):
        kinds = sorted({type(d).__name__ for d in detections}) if isinstance(detections, (list, tuple)) else []
        got = f"a list of {', '.join(kinds)}" if kinds else type(detections).__name__
        raise StageError("detector", TypeError(f"detect() must return a list of Detection, got {got}"))
    size = (frame.camera.height, frame.camera.width)
    kept, dropped = [], []
    for i, det in enumerate(detections):
        what = f"detection {i} (obj_id {det.obj_id})"
        if det.mask.shape != size:
            dropped.append(("mask of wrong size", f"{what}: mask of wrong size: {det.mask.shape[1]}x"
                            f"{det.mask.shape[0]}, frame is {size[1]}x{size[0]}"))
        elif det.obj_id not in known:
            dropped.append(("unknown obj_id", f"{what}: unknown obj_id; the dataset's objects are {sorted(known)}"))
        elif not det.mask.any():
            dropped.append(("empty mask", f"{what}: empty mask"))
        elif det.obj_id in models:
            kept.append(det)
    return kept, dropped


class StageError(Exception):
    def __init__(self, stage: str, error: BaseException) -> None:
        super().__init__(f"{type(error).__name__}: {error}")
        self.stage = stage


def _stage(name: str, fn: Callable, *args):
    try:
        return fn(*args)
    except (KeyboardInterrupt, MemoryError):
        raise
    except Exception as exc:  # one image must not end a long run
        raise StageError(name, exc) from exc


def image_targets(split: BopSplit) -> dict[tuple[int, int], list[int]]:
    """Target object ids per image, in file order (scene, then image).

    Every target image is there, also one that scene_camera.json lacks: reading
    it fails, and the run reports it as skipped, instead of never seeing it.
    """
    targets: dict[tuple[int, int], list[int]] = defaultdict(list)
    for t in split.targets():
        targets[(t.scene_id, t.im_id)].append(t.obj_id)
    return dict(sorted(targets.items()))


def _read_frame(split: BopSplit, key: tuple[int, int]) -> Frame | Skipped:
    """The frame of ``key``, or why it cannot be used (unreadable, or no valid depth pixel)."""
    try:
        frame = split.frame(*key)
    except PosekitError as exc:
        return Skipped(key, "read", str(exc))
    except (KeyboardInterrupt, MemoryError):
        raise
    except Exception as exc:  # a decoder's own error: still this image's fault
        return Skipped(key, "read", f"{type(exc).__name__}: {exc}")
    if not (frame.depth > 0).any():
        try:
            where = str(split.image_file(*key, "depth"))
        except PosekitError:
            where = f"{split.path} scene {key[0]} image {key[1]}"
        return Skipped(key, "read", f"{where}: no valid depth (all pixels zero or NaN)", reason="no valid depth")
    return frame


def process_image(
    split: BopSplit,
    pipeline: Pipeline,
    key: tuple[int, int],
    obj_ids: Sequence[int],
    *,
    keep_hyps: bool = False,
) -> ImageResult:
    """Read and process one image of ``split`` (set up already); never raises for a bad image.

    Args:
        split: the split, ``pipeline`` set up on it.
        pipeline: the combination to run.
        key: (scene_id, im_id).
        obj_ids: the image's target objects (empty: every object of the dataset).
        keep_hyps: return the hypotheses too (for ``run_split``'s ``on_image``).
    """
    models_all = split.models
    models = {o: models_all[o] for o in (obj_ids or sorted(models_all)) if o in models_all}
    t0 = time.perf_counter()
    frame = _read_frame(split, key)
    read = time.perf_counter() - t0
    if isinstance(frame, Skipped):
        return ImageResult(key, skipped=frame, stage_seconds={"read": read})
    t0 = time.perf_counter()
    try:
        hyps, times, dropped = pipeline.run_image(frame, models, known=models_all)
    except StageError as exc:
        return ImageResult(key, skipped=Skipped(key, exc.stage, str(exc)), stage_seconds={"read": read})
    elapsed = time.perf_counter() - t0
    rows = [ResultRow(key[0], key[1], h.obj_id, h.score, h.pose.R, h.pose.t, elapsed) for h in hyps]
    return ImageResult(key, rows, None, [Skipped(key, "detector", msg, reason) for reason, msg in dropped],
                       hyps if keep_hyps else None, elapsed, {"read": read, **times})
