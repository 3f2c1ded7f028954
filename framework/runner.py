"""The driver side of a run: a combination over a dataset split, journalled, resumable, locked.

:func:`run_split` takes the images to do, locks the results file against a
second run, checks that what an earlier run left was produced with the same
settings (:mod:`posekit.journal`), hands the remaining images to an executor
(:mod:`posekit.executors`) and journals each result as it comes; when the
split is finished the journal becomes the results CSV, rows in the split's
file order, whatever executor ran them. :func:`run_splits` does the same for
several pipelines on the same images, interleaved image by image in one pool
(what ``posekit compare`` measures its methods with). :class:`RunSummary`
counts what was done, skipped (and why), dropped, and the time per stage.
"""
from __future__ import annotations

import contextlib
import os
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .datasets import BopDataset
from .errors import PosekitError
from .journal import ResultsJournal, provenance
from .pipeline import STAGES, ImageResult, Pipeline, Skipped, image_targets
from .results import ResultRow, read_results
from .types import PoseHypothesis

if TYPE_CHECKING:  # pragma: no cover
    from .executors import Executor

__all__ = ["RunInterrupted", "RunSummary", "run_split", "run_splits"]


def _n(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"


@dataclass
class RunSummary:
    """What a run did.

    Attributes:
        out: the results file.
        n_images: images processed in this run.
        n_resumed: images of the run's list already done by an earlier run.
        n_rows: rows this run wrote.
        seconds: sum of the processed images' times (detector, pose, verifier).
        stage_seconds: sum over the processed images of each stage's seconds (read included).
        skipped: images not processed, with why.
        dropped: bad detections left out of processed images.
        retried: tasks resubmitted after a worker failure (distributed executors).
        executor: the executor's name.
        wall_seconds: wall-clock time of the processing loop, setup included.
        startup_seconds: of which before the first image (setup, starting workers).
        interrupted: the run was stopped (Ctrl-C) before it finished.
        alongside: the other results files of an interleaved run (:func:`run_splits`), whose images
            shared the loop (and its wall clock) with this one's.
    """

    out: Path
    n_images: int = 0
    n_resumed: int = 0
    n_rows: int = 0
    seconds: float = 0.0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    skipped: list[Skipped] = field(default_factory=list)
    dropped: list[Skipped] = field(default_factory=list)
    retried: int = 0
    executor: str = "local"
    wall_seconds: float = 0.0
    startup_seconds: float = 0.0
    interrupted: bool = False
    alongside: list[str] = field(default_factory=list)

    def skipped_by_reason(self) -> Counter:
        return Counter(f"{s.stage}: {s.reason}" for s in self.skipped)

    def dropped_by_reason(self) -> Counter:
        return Counter(f"{s.stage}: {s.reason}" for s in self.dropped)

    def mean_stage_seconds(self) -> dict[str, float]:
        """Seconds per processed image of each stage, in :data:`~posekit.pipeline.STAGES` order."""
        if not self.n_images:
            return {}
        return {s: self.stage_seconds[s] / self.n_images for s in STAGES if s in self.stage_seconds}

    def lines(self) -> list[str]:
        out = [(f"{_n(self.n_images, 'image')} processed, {self.n_resumed} already done, "
                f"{_n(self.n_rows, 'row')} -> {self.out}")]
        if self.n_images:
            line = f"mean time per image {self.seconds / self.n_images:.3f} s"
            stages = self.mean_stage_seconds()
            work = [f"{s} {v:.3f} s" for s, v in stages.items() if s != "read"]
            if work:
                line += " (" + ", ".join(work) + ")"
            if "read" in stages:
                line += f"; reading the images {stages['read']:.3f} s"
            out.append(line)
        if self.wall_seconds > 0:
            done = self.n_images + len(self.skipped)
            line = (f"{_n(done, 'image')} in {self.wall_seconds:.1f} s wall clock ({done / self.wall_seconds:.2f} "
                    f"images/s, {self.executor} executor")
            steady = self.wall_seconds - self.startup_seconds
            if self.startup_seconds > 0 and steady > 0:
                line += f"; {self.startup_seconds:.1f} s setting up, then {done / steady:.2f} images/s"
            if self.alongside:
                line += f"; interleaved with {', '.join(Path(a).name for a in self.alongside)}"
            out.append(line + ")")
        if self.retried:
            out.append(f"{_n(self.retried, 'task')} retried after worker failures ({self.executor} executor)")
        if self.skipped:
            out.append(f"{_n(len(self.skipped), 'image')} skipped:")
            out += [f"  {n} x {reason}" for reason, n in self.skipped_by_reason().most_common()]
            out += [f"  scene {s.key[0]} image {s.key[1]} ({s.stage}): {s.error}" for s in self.skipped[:20]]
        if self.dropped:
            out.append(f"{_n(len(self.dropped), 'detection')} dropped:")
            out += [f"  {n} x {reason}" for reason, n in self.dropped_by_reason().most_common()]
            out += [f"  scene {s.key[0]} image {s.key[1]} ({s.stage}): {s.error}" for s in self.dropped[:20]]
        return out

    def as_dict(self) -> dict[str, Any]:
        """The summary as JSON-ready values (``OUT.run.json``'s ``last_run``)."""
        return {
            "out": str(self.out), "images_processed": self.n_images, "images_already_done": self.n_resumed,
            "rows": self.n_rows, "seconds": self.seconds,
            "time_per_image": self.seconds / self.n_images if self.n_images else None,
            "stage_seconds": {s: self.stage_seconds[s] for s in STAGES if s in self.stage_seconds},
            "stage_seconds_per_image": self.mean_stage_seconds(),
            "skipped": [{"scene_id": s.key[0], "im_id": s.key[1], "stage": s.stage, "reason": s.reason,
                         "error": s.error} for s in self.skipped],
            "skipped_by_reason": dict(self.skipped_by_reason()),
            "dropped_by_reason": dict(self.dropped_by_reason()),
            "retried": self.retried, "executor": self.executor, "wall_seconds": self.wall_seconds,
            "startup_seconds": self.startup_seconds, "interrupted": self.interrupted, "alongside": self.alongside,
        }


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run_split` (or :func:`run_splits`); the journals keep what was done.

    Attributes:
        summary: what the run did before it stopped.
        journal: the journal file that holds the finished images (resume by running again).
        saved: images finished by this run (journalled).
        parts: (summary, journal, saved) of every results file (:func:`run_splits`; the one above for one).
    """

    def __init__(self, summary: RunSummary, journal: Path, saved: int,
                 parts: list[tuple[RunSummary, Path, int]] | None = None) -> None:
        super().__init__(f"interrupted: {_n(saved, 'image')} saved in {journal}")
        self.summary, self.journal, self.saved = summary, journal, saved
        self.parts = parts if parts is not None else [(summary, journal, saved)]


def _resume_state(journal: ResultsJournal) -> tuple[list[ResultRow], set[tuple[int, int]]]:
    """Rows and done keys of an earlier run: the finished results file and the journal."""
    rows, done = journal.recover()
    if journal.out.exists():
        previous = read_results(journal.out)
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
    fresh: bool = False,
) -> RunSummary:
    """Run ``pipeline`` on the split's target images, writing BOP results to ``out``.

    Resumable: images already in ``out`` or in its journal are skipped, when
    they were produced with the same settings (else :class:`~posekit.journal.ResumeError`
    names what differs); ``fresh`` starts over instead. While it runs, ``out``
    is locked: a second run to it raises ResumeError. ``limit`` keeps the first
    N target images (file order, N >= 1); ``keys`` gives them explicitly.
    ``executor`` says where images are processed (default: here, one after the
    other, :class:`posekit.executors.LocalExecutor`); any executor gives the
    same file, rows sorted by the split's file order.

    Raises:
        RunInterrupted: on Ctrl-C, after journalling what was finished.
        PosekitError: a bad limit, an unreadable split, depth in another unit than the ground truth
            (:meth:`BopSplit.check_depth_scale`), a refused resume.
    """
    return _run(dataset, split_name, [(pipeline, out)], limit=limit, keys=keys, progress=progress,
                on_image=on_image, executor=executor, fresh=fresh)[0]


def run_splits(
    dataset: BopDataset,
    split_name: str,
    runs: Sequence[tuple[Pipeline, str | os.PathLike[str]]],
    *,
    limit: int | None = None,
    keys: Sequence[tuple[int, int]] | None = None,
    progress: bool = True,
    executor: Executor | None = None,
    fresh: bool = False,
) -> list[RunSummary]:
    """:func:`run_split` for several (pipeline, results file) pairs on the same images, interleaved.

    The images go to the executor image by image, each pipeline's in turn
    (image 1 for every pipeline, then image 2, ...), in one pool whose workers
    hold every pipeline: the methods' times per image are measured under the
    same load, which a host's drift between two sequential runs would skew.
    Each results file is its own journalled, resumable, locked run, the same file
    :func:`run_split` writes. Returns one summary per pair, in their order.

    Raises:
        RunInterrupted: on Ctrl-C, after journalling what was finished (its ``parts``: every pair's).
        PosekitError: as :func:`run_split`; two pairs naming one results file.
    """
    outs = [Path(out).resolve() for _, out in runs]
    if len(set(outs)) != len(outs):
        raise PosekitError(f"results files {', '.join(str(Path(o)) for _, o in runs)}: each run needs its own file")
    return _run(dataset, split_name, list(runs), limit=limit, keys=keys, progress=progress, on_image=None,
                executor=executor, fresh=fresh)


@dataclass
class _Run:
    """One results file of a run: its pipeline, journal and what is left to do."""

    pipeline: Pipeline
    journal: ResultsJournal
    header: dict[str, Any]
    rows: list[ResultRow]
    summary: RunSummary
    remaining: list[tuple[int, int]]


def _run(dataset: BopDataset, split_name: str, pairs: list[tuple[Pipeline, Any]], *, limit, keys, progress,
         on_image, executor, fresh) -> list[RunSummary]:
    from tqdm import tqdm

    from .executors import LocalExecutor, check_not_bootstrapping

    check_not_bootstrapping()  # a spawned worker re-running an unguarded script: say so, before any lock is taken
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise PosekitError(f"limit {limit!r}: give a number of images >= 1 (or none for all)")
    executor = executor if executor is not None else LocalExecutor()
    split = dataset.split(split_name)
    targets = image_targets(split)
    todo = list(keys) if keys is not None else list(targets)
    if limit is not None:
        todo = todo[:limit]
    split.check_depth_scale(todo)  # depth in another unit than the ground truth's: refused before any work
    with contextlib.ExitStack() as locks:
        runs = []
        for pipeline, out in pairs:
            out = Path(out)
            out.parent.mkdir(parents=True, exist_ok=True)
            journal = ResultsJournal(out)
            header = provenance(dataset, split_name, pipeline)
            locks.enter_context(journal.lock)
            if fresh:
                journal.discard()
            journal.check_resumable(header)
            rows, done = _resume_state(journal)
            summary = RunSummary(out=out, n_resumed=sum(1 for k in todo if k in done), executor=executor.name)
            runs.append(_Run(pipeline, journal, header, rows, summary, [k for k in todo if k not in done]))
        active = [run for run in runs if run.remaining]  # a finished file's pipeline is not even set up
        if len(active) > 1:
            for run in active:
                run.summary.alongside = [str(r.summary.out) for r in active if r is not run]
        try:
            for run in active:
                run.journal.start(run.header)
            if active:
                label = " + ".join(run.pipeline.label for run in active)
                total = sum(len(run.remaining) for run in active)
                _process(executor, split, active, todo, targets, on_image,
                         tqdm(total=total, desc=f"{label} on {dataset.name}/{split_name}", unit="img",
                              disable=not progress))
        except KeyboardInterrupt:
            for run in runs:
                run.summary.interrupted = True
                run.journal.abandon()
            parts = [(r.summary, r.journal.path, r.journal.appended) for r in runs]
            raise RunInterrupted(*parts[0], parts=parts) from None
        except BaseException:
            for run in runs:
                run.journal.abandon()
            raise
        order = {k: i for i, k in enumerate(split.image_keys())}
        for run in runs:
            run.rows.sort(key=lambda r: (order.get((r.scene_id, r.im_id), len(order)), r.key, -r.score))
            run.journal.finish(run.rows, run.header, run.summary.as_dict())
    return [run.summary for run in runs]


def _process(executor: Executor, split, runs: list[_Run], todo: list[tuple[int, int]],
             targets: dict[tuple[int, int], list[int]], on_image, bar) -> None:
    """Hand every run's remaining images to the executor, image by image; journal and count each result."""
    t_start = time.perf_counter()
    left = [set(run.remaining) for run in runs]
    tasks = [(i, k, list(targets.get(k, []))) for k in todo for i in range(len(runs)) if k in left[i]]
    results = executor.run_many(split, [run.pipeline for run in runs], tasks, keep_hyps=on_image is not None)
    try:
        for which, result in results:
            run = runs[which]
            if result.skipped is None or result.skipped.stage != "worker":
                run.journal.append(result.key, result.rows)  # a lost image is not done: a rerun retries it
            _account(run.summary, result)
            run.rows += result.rows
            if on_image is not None and result.skipped is None:
                on_image(result.key, result.hyps or [])
            bar.update(1)
            timed = [r.summary for r in runs if r.summary.n_images]
            if timed:
                bar.set_postfix(s_per_img="/".join(f"{s.seconds / s.n_images:.2f}" for s in timed))
    finally:
        results.close()  # stops a distributed executor's workers even when interrupted
        for run in runs:
            run.summary.retried = executor.retried
            run.summary.startup_seconds = executor.startup_seconds
            run.summary.wall_seconds = time.perf_counter() - t_start
        bar.close()


def _account(summary: RunSummary, result: ImageResult) -> None:
    """Add one image's outcome to the summary."""
    summary.dropped += result.dropped
    if result.skipped is not None:
        summary.skipped.append(result.skipped)
        return
    summary.n_images += 1
    summary.n_rows += len(result.rows)
    summary.seconds += result.seconds
    for stage, seconds in result.stage_seconds.items():
        summary.stage_seconds[stage] = summary.stage_seconds.get(stage, 0.0) + seconds
