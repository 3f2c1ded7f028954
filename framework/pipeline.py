"""Running a combination (detector, pose estimator, verifier) over a dataset split.

Results are journalled per image: each finished image's rows are appended to
``OUT.partial`` in one write, followed by a line ``#done scene_id im_id``; a
rerun keeps the complete blocks, drops a torn tail, and goes on with the
images not yet done. When the split is finished the journal becomes the
results CSV in one atomic rename, rows in file order. A frame that cannot be
read or a plugin that raises on one image is reported and skipped: the run
goes on, and the summary counts what was skipped and why.
"""
from __future__ import annotations

import os
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .datasets import BopDataset, BopSplit
from .errors import PosekitError
from .interfaces import Detector, PoseEstimator, SymmetryResolver
from .manager import get_plugin
from .registry import Combination
from .results import ResultRow, format_row, parse_row, read_results, write_results
from .types import Detection, Frame, PoseHypothesis

__all__ = ["Pipeline", "RunSummary", "run_split", "image_targets", "ResultsJournal"]

DONE_MARK = "#done"


@dataclass
class Skipped:
    """An image the run could not process."""

    key: tuple[int, int]
    stage: str  # "read", "detector", "pose", "verifier"
    error: str


@dataclass
class RunSummary:
    """What a run did."""

    out: Path
    n_images: int = 0  # images processed in this run
    n_resumed: int = 0  # images already done by an earlier run
    n_rows: int = 0
    seconds: float = 0.0  # sum of per-image times of this run
    skipped: list[Skipped] = field(default_factory=list)

    def skipped_by_reason(self) -> Counter:
        return Counter(f"{s.stage}: {s.error.split(':')[0]}" for s in self.skipped)

    def lines(self) -> list[str]:
        out = [f"{self.n_images} images processed, {self.n_resumed} already done, {self.n_rows} rows -> {self.out}"]
        if self.n_images:
            out.append(f"mean time per image {self.seconds / self.n_images:.3f} s")
        if self.skipped:
            out.append(f"{len(self.skipped)} images skipped:")
            out += [f"  {n} x {reason}" for reason, n in self.skipped_by_reason().most_common()]
            out += [f"  scene {s.key[0]} image {s.key[1]} ({s.stage}): {s.error}" for s in self.skipped[:20]]
        return out


class Pipeline:
    """A detector (optional), a pose estimator and a verifier, built from a combination."""

    def __init__(self, combination: Combination, overrides: dict[str, dict[str, Any]] | None = None) -> None:
        self.combination = combination
        params = {k: combination.params_for(k) for k in ("detector", "pose", "verifier")}
        for kind, extra in (overrides or {}).items():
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

    def process(self, frame: Frame, models: dict) -> tuple[list[PoseHypothesis], dict[str, float]]:
        """Run the stages on one frame; returns hypotheses and per-stage seconds.

        A stage that raises is re-raised as ``StageError`` naming the stage.
        """
        times: dict[str, float] = {}
        detections: list[Detection] | None = None
        if self.detector is not None:
            t0 = time.perf_counter()
            detections = _stage("detector", self.detector.detect, frame)
            detections = [d for d in detections if d.obj_id in models]
            times["detector"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        hyps = _stage("pose", self.pose.estimate, frame, detections, models)
        times["pose"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        hyps = _stage("verifier", self.verifier.resolve, frame, hyps, models)
        times["verifier"] = time.perf_counter() - t0
        return hyps, times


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
                _, sid, im = line.split()
                done.add((int(sid), int(im)))
                rows += block
                block = []
                good_end = pos
            elif line:
                try:
                    block.append(parse_row(line))
                except PosekitError:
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
) -> RunSummary:
    """Run ``pipeline`` on the split's target images, writing BOP results to ``out``.

    Resumable: images already in ``out`` or in its journal are skipped. ``limit``
    keeps the first N target images (file order); ``keys`` gives them explicitly.
    """
    from tqdm import tqdm

    split = dataset.split(split_name)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    targets = image_targets(split)
    todo = list(keys) if keys is not None else list(targets)
    if limit is not None:
        todo = todo[:limit]
    journal = ResultsJournal(out)
    rows, done = journal.recover()
    if out.exists():
        previous = read_results(out)
        done |= {(r.scene_id, r.im_id) for r in previous}
        rows = previous + [r for r in rows if (r.scene_id, r.im_id) not in {(p.scene_id, p.im_id) for p in previous}]
    summary = RunSummary(out=out, n_resumed=sum(1 for k in todo if k in done))
    remaining = [k for k in todo if k not in done]
    models_all = split.models
    if remaining:
        pipeline.setup(split)
    bar = tqdm(remaining, desc=f"{pipeline.label} on {dataset.name}/{split_name}", unit="img", disable=not progress)
    for key in bar:
        obj_ids = targets.get(key) or sorted(models_all)
        models = {o: models_all[o] for o in obj_ids if o in models_all}
        try:
            frame = split.frame(*key)
        except PosekitError as exc:
            summary.skipped.append(Skipped(key, "read", str(exc)))
            journal.append(key, [])
            continue
        t0 = time.perf_counter()
        try:
            hyps, _ = pipeline.process(frame, models)
        except StageError as exc:
            summary.skipped.append(Skipped(key, exc.stage, str(exc)))
            journal.append(key, [])
            continue
        elapsed = time.perf_counter() - t0
        new = [ResultRow(key[0], key[1], h.obj_id, h.score, h.pose.R, h.pose.t, elapsed) for h in hyps]
        journal.append(key, new)
        rows += new
        summary.n_images += 1
        summary.n_rows += len(new)
        summary.seconds += elapsed
        if on_image is not None:
            on_image(key, hyps)
        bar.set_postfix(s_per_img=f"{summary.seconds / summary.n_images:.2f}")
    order = {k: i for i, k in enumerate(split.image_keys())}
    rows.sort(key=lambda r: (order.get((r.scene_id, r.im_id), len(order)), -r.score))
    journal.finish(rows)
    return summary
