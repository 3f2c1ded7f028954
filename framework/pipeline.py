"""Running a combination (detector, pose estimator, verifier) over a dataset split.

Results are journalled per image: each finished image's rows are appended to
``OUT.partial`` in one write, followed by a line ``#done scene_id im_id``; a
rerun keeps the complete blocks, drops a torn tail, and goes on with the
images not yet done. When the split is finished the journal becomes the
results CSV in one atomic rename, rows in file order. A frame that cannot be
read (missing or corrupt file, no valid depth pixel) or a plugin that raises
or returns garbage on one image is reported and skipped; a detection with a
mask of the wrong size, an unknown obj_id or an empty mask is dropped and
reported. The run goes on, and the summary counts what was skipped and why.
Images are processed by an executor (:mod:`posekit.executors`): here, or
spread over a Ray cluster; the journal and the final file are the same.
"""
from __future__ import annotations

import os
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .datasets import BopDataset, BopSplit
from .errors import PosekitError
from .interfaces import Detector, PoseEstimator, SymmetryResolver
from .manager import get_plugin
from .registry import Combination
from .results import ResultRow, format_row, parse_row, read_results, write_results
from .types import Detection, Frame, PoseHypothesis

if TYPE_CHECKING:  # pragma: no cover
    from .executors import Executor

__all__ = ["Pipeline", "RunSummary", "run_split", "image_targets", "ResultsJournal", "Skipped", "ImageResult",
           "process_image"]

DONE_MARK = "#done"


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
class RunSummary:
    """What a run did."""

    out: Path
    n_images: int = 0  # images processed in this run
    n_resumed: int = 0  # images already done by an earlier run
    n_rows: int = 0
    seconds: float = 0.0  # sum of per-image times of this run
    skipped: list[Skipped] = field(default_factory=list)  # images not processed
    dropped: list[Skipped] = field(default_factory=list)  # bad detections left out of processed images
    retried: int = 0  # tasks resubmitted after a worker failure (distributed executors)
    executor: str = "local"
    wall_seconds: float = 0.0  # wall-clock time of the processing loop, setup included
    startup_seconds: float = 0.0  # of which before the first image (setup, starting workers)

    def skipped_by_reason(self) -> Counter:
        return Counter(f"{s.stage}: {s.reason}" for s in self.skipped)

    def dropped_by_reason(self) -> Counter:
        return Counter(f"{s.stage}: {s.reason}" for s in self.dropped)

    def lines(self) -> list[str]:
        out = [f"{self.n_images} images processed, {self.n_resumed} already done, {self.n_rows} rows -> {self.out}"]
        if self.n_images:
            out.append(f"mean time per image {self.seconds / self.n_images:.3f} s")
        if self.wall_seconds > 0:
            done = self.n_images + len(self.skipped)
            line = (f"{done} images in {self.wall_seconds:.1f} s wall clock ({done / self.wall_seconds:.2f} images/s, "
                    f"{self.executor} executor")
            steady = self.wall_seconds - self.startup_seconds
            if self.startup_seconds > 0 and steady > 0:
                line += f"; {self.startup_seconds:.1f} s setting up, then {done / steady:.2f} images/s"
            out.append(line + ")")
        if self.retried:
            out.append(f"{self.retried} tasks retried after worker failures ({self.executor} executor)")
        if self.skipped:
            out.append(f"{len(self.skipped)} images skipped:")
            out += [f"  {n} x {reason}" for reason, n in self.skipped_by_reason().most_common()]
            out += [f"  scene {s.key[0]} image {s.key[1]} ({s.stage}): {s.error}" for s in self.skipped[:20]]
        if self.dropped:
            out.append(f"{len(self.dropped)} detections dropped:")
            out += [f"  {n} x {reason}" for reason, n in self.dropped_by_reason().most_common()]
            out += [f"  scene {s.key[0]} image {s.key[1]} ({s.stage}): {s.error}" for s in self.dropped[:20]]
        return out


@dataclass
class ImageResult:
    """What processing one image gave: its rows, or why it was skipped.

    Attributes:
        key: (scene_id, im_id).
        rows: result rows (empty when skipped or nothing found).
        skipped: why the image was not processed, or None.
        dropped: detections left out (bad mask size, unknown object, empty mask).
        hyps: the hypotheses (only when asked for, for ``on_image``).
        seconds: processing time of the image.
    """

    key: tuple[int, int]
    rows: list[ResultRow] = field(default_factory=list)
    skipped: Skipped | None = None
    dropped: list[Skipped] = field(default_factory=list)
    hyps: list[PoseHypothesis] | None = None
    seconds: float = 0.0


class Pipeline:
    """A detector (optional), a pose estimator and a verifier, built from a combination."""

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
            detector_params = dict(params["detector"])
            if combination.trainset is not None and "trainset" not in detector_params:
                from .manager import get_record

                if "trainset" in get_record("detector", combination.detector).defaults:
                    detector_params["trainset"] = combination.trainset
            self.detector = get_plugin("detector", combination.detector, **detector_params)
        self.verifier: SymmetryResolver = get_plugin("verifier", combination.verifier, **params["verifier"])

    @property
    def label(self) -> str:
        """Method name for results files (no underscores)."""
        if self.detector is None:
            parts = [self.combination.pose] + ([self.combination.verifier] if self.combination.verifier != "none" else [])
            return "+".join(parts).replace("_", "-")
        return self.combination.label().replace("_", "-")

    def setup(self, split: BopSplit) -> None:
        for plugin in (self.detector, self.pose, self.verifier):
            if plugin is not None:
                plugin.setup(split)

    @property
    def plugins(self) -> dict[str, Detector | PoseEstimator | SymmetryResolver]:
        """The plugins by kind (no detector for a full-scene estimator)."""
        out = {"detector": self.detector, "pose": self.pose, "verifier": self.verifier}
        return {k: v for k, v in out.items() if v is not None}

    def process(self, frame: Frame, models: dict) -> tuple[list[PoseHypothesis], dict[str, float]]:
        """Run the stages on one frame; returns hypotheses and per-stage seconds.

        A stage that raises is re-raised as ``StageError`` naming the stage.
        Detections of objects not in ``models`` (and invalid ones) are left out.
        """
        hyps, times, _ = self.run_image(frame, models)
        return hyps, times

    def run_image(
        self, frame: Frame, models: dict, known: Collection[int] | None = None
    ) -> tuple[list[PoseHypothesis], dict[str, float], list[tuple[str, str]]]:
        """:meth:`process` that also says which detections it dropped and why.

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
            detections, dropped = _valid_detections(detections, frame, models, set(known or models))
            times["detector"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        hyps = _checked("pose", _stage("pose", self.pose.estimate, frame, detections, models))
        times["pose"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        hyps = _checked("verifier", _stage("verifier", self.verifier.resolve, frame, hyps, models))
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
    """Target object ids per image, in the split's file order."""
    targets: dict[tuple[int, int], list[int]] = defaultdict(list)
    for t in split.targets():
        targets[(t.scene_id, t.im_id)].append(t.obj_id)
    order = {k: i for i, k in enumerate(split.image_keys())}
    return dict(sorted(targets.items(), key=lambda kv: order.get(kv[0], len(order))))


class ResultsJournal:
    """Append-only per-image journal next to the results file (``OUT.partial``)."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.path = self.out.with_name(self.out.name + ".partial")

    def recover(self) -> tuple[list[ResultRow], set[tuple[int, int]]]:
        """Rows and image keys of complete blocks; a torn tail is cut off the file."""
        done: set[tuple[int, int]] = set()
        rows: list[ResultRow] = []
        if not self.path.exists():
            return rows, done
        data = self.path.read_bytes()
        good_end, block = 0, []
        pos = 0
        for raw in data.splitlines(keepends=True):
            pos += len(raw)
            if not raw.endswith(b"\n"):
                break  # torn last line
            line = raw.decode("utf-8", errors="replace").strip()
            if line.startswith(DONE_MARK):
                key = _done_key(line)
                if key is None:
                    break  # a damaged mark: redo from here
                done.add(key)
                rows += block
                block = []
                good_end = pos
            elif line:
                try:
                    block.append(parse_row(line))
                except (PosekitError, ValueError):
                    break  # a damaged block: redo it
        if good_end != len(data):
            with open(self.path, "r+b") as fh:
                fh.truncate(good_end)
        return rows, done

    def append(self, key: tuple[int, int], rows: Sequence[ResultRow]) -> None:
        text = "".join(format_row(r) + "\n" for r in rows) + f"{DONE_MARK} {key[0]} {key[1]}\n"
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())

    def finish(self, rows: Iterable[ResultRow]) -> None:
        write_results(self.out, rows)
        self.path.unlink(missing_ok=True)


def _done_key(line: str) -> tuple[int, int] | None:
    """(scene_id, im_id) of a ``#done SID IM`` line, None when it is malformed."""
    parts = line.split()
    if len(parts) != 3 or parts[0] != DONE_MARK or not (parts[1].isdigit() and parts[2].isdigit()):
        return None
    return int(parts[1]), int(parts[2])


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
    frame = _read_frame(split, key)
    if isinstance(frame, Skipped):
        return ImageResult(key, skipped=frame)
    t0 = time.perf_counter()
    try:
        hyps, _, dropped = pipeline.run_image(frame, models, known=models_all)
    except StageError as exc:
        return ImageResult(key, skipped=Skipped(key, exc.stage, str(exc)))
    elapsed = time.perf_counter() - t0
    rows = [ResultRow(key[0], key[1], h.obj_id, h.score, h.pose.R, h.pose.t, elapsed) for h in hyps]
    return ImageResult(key, rows, None, [Skipped(key, "detector", msg, reason) for reason, msg in dropped],
                       hyps if keep_hyps else None, elapsed)


def _resume_state(out: Path, journal: ResultsJournal) -> tuple[list[ResultRow], set[tuple[int, int]]]:
    """Rows and done keys of an earlier run: the finished results file and the journal."""
    rows, done = journal.recover()
    if out.exists():
        previous = read_results(out)
        have = {(p.scene_id, p.im_id) for p in previous}
        done |= have
        rows = previous + [r for r in rows if (r.scene_id, r.im_id) not in have]
    return rows, done


def run_split(
    dataset: BopDataset,
    split_name: str,
    pipeline: Pipeline,
    out: str | os.PathLike[str],
    *,
    limit: int | None = None,
    keys: Sequence[tuple[int, int]] | None = None,
    progress: bool = True,
    on_image: Callable[[tuple[int, int], list[PoseHypothesis]], None] | None = None,
    executor: Executor | None = None,
) -> RunSummary:
    """Run ``pipeline`` on the split's target images, writing BOP results to ``out``.

    Resumable: images already in ``out`` or in its journal are skipped. ``limit``
    keeps the first N target images (file order); ``keys`` gives them explicitly.
    ``executor`` says where images are processed (default: here, one after the
    other, :class:`posekit.executors.LocalExecutor`); any executor gives the same
    file, rows sorted by the split's file order.
    """
    from tqdm import tqdm

    from .executors import LocalExecutor

    executor = executor if executor is not None else LocalExecutor()
    split = dataset.split(split_name)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    targets = image_targets(split)
    todo = list(keys) if keys is not None else list(targets)
    if limit is not None:
        todo = todo[:limit]
    journal = ResultsJournal(out)
    rows, done = _resume_state(out, journal)
    summary = RunSummary(out=out, n_resumed=sum(1 for k in todo if k in done), executor=executor.name)
    remaining = [k for k in todo if k not in done]
    bar = tqdm(total=len(remaining), desc=f"{pipeline.label} on {dataset.name}/{split_name}", unit="img",
               disable=not progress)
    t_start = time.perf_counter()
    if remaining:
        tasks = [(k, list(targets.get(k, []))) for k in remaining]
        results = executor.run(split, pipeline, tasks, keep_hyps=on_image is not None)
        try:
            for result in results:
                if result.skipped is None or result.skipped.stage != "worker":
                    journal.append(result.key, result.rows)  # a lost image is not done: a rerun retries it
                _account(summary, result)
                rows += result.rows
                if on_image is not None and result.skipped is None:
                    on_image(result.key, result.hyps or [])
                bar.update(1)
                if summary.n_images:
                    bar.set_postfix(s_per_img=f"{summary.seconds / summary.n_images:.2f}")
        finally:
            results.close()  # stops a distributed executor's workers even when interrupted
            summary.retried = executor.retried
            summary.startup_seconds = executor.startup_seconds
            bar.close()
        summary.wall_seconds = time.perf_counter() - t_start
    order = {k: i for i, k in enumerate(split.image_keys())}
    rows.sort(key=lambda r: (order.get((r.scene_id, r.im_id), len(order)), -r.score))
    journal.finish(rows)
    return summary


def _account(summary: RunSummary, result: ImageResult) -> None:
    """Add one image's outcome to the summary."""
    summary.dropped += result.dropped
    if result.skipped is not None:
        summary.skipped.append(result.skipped)
        return
    summary.n_images += 1
    summary.n_rows += len(result.rows)
    summary.seconds += result.seconds
