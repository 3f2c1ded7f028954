"""Where :func:`posekit.pipeline.run_split` processes its images.

An executor takes a split, a pipeline and the images to do, and yields one
:class:`~posekit.pipeline.ImageResult` per image, in any order, as images
finish; ``run_split`` journals each result as it comes and sorts the final
file, so every executor writes the same rows.

* :class:`LocalExecutor`: here, one image after the other.
* :class:`ProcessExecutor`: over N processes of this machine, one CPU thread
  each (on a small machine this beats one process with N threads: the torch
  stages of one image do not keep several cores busy).
* :class:`RayExecutor`: spread over a Ray cluster (``pip install posekit[ray]``).
  One actor per worker holds a pipeline built from the same combination; the
  object models and what the plugins' ``setup`` built (PPF tables, through
  :meth:`~posekit.interfaces.Plugin.export_state`) are put in the object store
  once and installed in every worker, which reads its frames itself from the
  dataset folder (a filesystem all nodes share). A task lost with its worker
  (the process died, the node went away) is resubmitted to a fresh worker up to
  ``max_attempts`` times; a plugin that raises on an image is that image's
  :class:`~posekit.pipeline.Skipped`, as with the local executor, not a retry.

Ray is imported only inside :class:`RayExecutor`'s methods.
"""
from __future__ import annotations

import os
import sys
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

from .datasets import BopDataset
from .errors import PosekitError

if TYPE_CHECKING:  # pragma: no cover
    from .datasets import BopSplit
    from .pipeline import ImageResult, Pipeline
    from .types import ObjectModel

__all__ = ["Executor", "LocalExecutor", "ProcessExecutor", "RayExecutor", "ExecutorError", "make_executor"]

#: One task: an image key and its target obj_ids (empty: every object).
Task = tuple[tuple[int, int], Sequence[int]]


class ExecutorError(PosekitError):
    """An executor cannot start (Ray missing, cluster unreachable, workers failing to start)."""


class Executor(ABC):
    """Processes images of a split with a pipeline; results in any order."""

    #: Short name for summaries ("local", "ray").
    name: str = ""

    def __init__(self) -> None:
        #: Tasks resubmitted after a worker failure (over all runs of this executor).
        self.retried = 0
        #: Seconds of the last run spent before the first image (setup, starting workers).
        self.startup_seconds = 0.0

    #: Tries per image before a task lost with its worker is reported (distributed executors).
    max_attempts: int = 1

    def _lost(self, task: Task, attempts: dict, error: str, requeue) -> ImageResult | None:
        """A task lost with its worker: requeue it, or after ``max_attempts`` tries its Skipped result."""
        from .pipeline import ImageResult, Skipped

        key = tuple(task[0])
        attempts[key] = attempts.get(key, 0) + 1
        if attempts[key] < self.max_attempts:
            self.retried += 1
            requeue(task)
            return None
        msg = f"lost {attempts[key]} times with its worker; last: {error}"
        return ImageResult(key, skipped=Skipped(key, "worker", msg, reason="worker lost"))

    @abstractmethod
    def run(self, split: BopSplit, pipeline: Pipeline, tasks: Sequence[Task], *,
            keep_hyps: bool = False) -> Iterator[ImageResult]:
        """Yield one result per task as each finishes.

        Args:
            split: the split the keys belong to.
            pipeline: the combination (not yet set up on ``split``).
            tasks: (key, target obj_ids) per image.
            keep_hyps: results carry their hypotheses (for ``on_image``).
        """


class LocalExecutor(Executor):
    """In this process, one image after the other, in task order."""

    name = "local"

    def run(self, split, pipeline, tasks, *, keep_hyps=False):
        from .pipeline import process_image

        t0 = time.perf_counter()
        pipeline.setup(split)
        self.startup_seconds = time.perf_counter() - t0
        for key, obj_ids in tasks:
            yield process_image(split, pipeline, key, obj_ids, keep_hyps=keep_hyps)


class _ShippedDataset(BopDataset):
    """A dataset whose object models came with the task (not read from models/ again)."""

    def __init__(self, root: str, models: dict[int, ObjectModel]) -> None:
        super().__init__(root)
        self._shipped = models

    def models(self) -> dict[int, ObjectModel]:  # type: ignore[override]
        return self._shipped


class PipelineWorker:
    """The state of one distributed worker: a pipeline set up on the split.

    Built from plain values, so that a Ray actor (or any other process) can
    make one. ``spec``: the dataset folder and split name, the combination and
    its overrides, the driver's ``sys.path`` (plugins it found) and POSEKIT_*
    settings. Building it imports the plugins (torch...), which overlaps with
    the driver's own setup; :meth:`install` then takes ``shipped`` =
    {"models": {obj_id: ObjectModel}, "states": {kind: export_state()}} from the
    driver and sets the pipeline up without rebuilding what was shipped.
    """

    def __init__(self, spec: dict[str, Any]) -> None:
        for path in reversed(spec.get("sys_path", [])):
            if path not in sys.path:
                sys.path.insert(0, path)
        os.environ.update(spec.get("env", {}))
        from .pipeline import Pipeline

        self.spec = spec
        self.pipeline = Pipeline(spec["combination"], spec["overrides"])
        self.split: BopSplit | None = None

    def install(self, shipped: dict[str, Any]) -> int:
        """Install the driver's models and plugin states, set up; returns the worker's process id."""
        self.split = _ShippedDataset(self.spec["root"], shipped["models"]).split(self.spec["split"])
        for kind, plugin in self.pipeline.plugins.items():
            state = shipped["states"].get(kind)
            if state is not None:
                plugin.import_state(state)
        self.pipeline.setup(self.split)
        return os.getpid()

    def ready(self) -> int:
        """The worker's process id (it answers once its earlier calls are done)."""
        return os.getpid()

    def process(self, key: tuple[int, int], obj_ids: Sequence[int], keep_hyps: bool) -> ImageResult:
        from .pipeline import process_image

        if self.split is None:
            raise RuntimeError("worker not set up: its install() failed")
        return process_image(self.split, self.pipeline, tuple(key), obj_ids, keep_hyps=keep_hyps)


_WORKER: PipelineWorker | None = None


def _process_init(spec: dict[str, Any], shipped: dict[str, Any], threads: int) -> None:
    """Initialiser of a :class:`ProcessExecutor` worker: thread limits first, then the pipeline."""
    global _WORKER
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)
    _WORKER = PipelineWorker(spec)
    _WORKER.install(shipped)


def _process_task(key: tuple[int, int], obj_ids: Sequence[int], keep_hyps: bool) -> ImageResult:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.process(key, obj_ids, keep_hyps)


class ProcessExecutor(Executor):
    """Images spread over ``workers`` processes of this machine (``threads`` CPU threads each).

    The driver sets the pipeline up once and hands the object models and the
    plugins' :meth:`~posekit.interfaces.Plugin.export_state` to every worker
    when it starts. A worker that dies (killed, out of memory) breaks the pool:
    a fresh pool takes the unfinished images, each up to ``max_attempts`` tries.
    """

    name = "processes"

    def __init__(self, workers: int | None = None, threads: int = 1, max_attempts: int = 3) -> None:
        super().__init__()
        if workers is not None and workers < 1:
            raise ExecutorError(f"--workers must be at least 1, got {workers}")
        self.workers = workers or os.cpu_count() or 1
        self.threads, self.max_attempts = max(1, int(threads)), max(1, int(max_attempts))

    def _pool(self, spec, shipped, n: int):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_process_init, initargs=(spec, shipped, self.threads))

    def run(self, split, pipeline, tasks, *, keep_hyps=False):
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        t0 = time.perf_counter()
        pipeline.setup(split)
        spec = worker_spec(split, pipeline)
        shipped = {"models": split.models, "states": {k: p.export_state() for k, p in pipeline.plugins.items()}}
        n = max(1, min(self.workers, len(tasks)))
        queue, attempts = deque(tasks), {}
        pool = self._pool(spec, shipped, n)
        self.startup_seconds = time.perf_counter() - t0
        try:
            while queue:
                running = {pool.submit(_process_task, tuple(k), list(o), keep_hyps): (k, o) for k, o in queue}
                queue.clear()
                broken = False
                while running:
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    for fut in done:
                        task = running.pop(fut)
                        try:
                            yield fut.result()
                        except BrokenProcessPool as exc:
                            broken = True
                            lost = self._lost(task, attempts, str(exc), queue.append)
                            if lost is not None:
                                yield lost
                if broken:
                    pool.shutdown(wait=False, cancel_futures=True)
                    pool = self._pool(spec, shipped, n)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def worker_spec(split: BopSplit, pipeline: Pipeline) -> dict[str, Any]:
    """What a :class:`PipelineWorker` in another process is built from (plain, picklable values)."""
    return {"root": str(split.dataset.root.resolve()), "split": split.name,
            "combination": pipeline.combination, "overrides": pipeline.overrides,
            "sys_path": [p for p in sys.path if p], "env": _posekit_env()}


def _posekit_env() -> dict[str, str]:
    """The driver's POSEKIT_* settings (cache and store folders), for workers."""
    return {k: v for k, v in os.environ.items() if k.startswith("POSEKIT_")}


class RayExecutor(Executor):
    """Images spread over a Ray cluster; one actor (1 CPU) per worker.

    Args:
        address: the cluster (``ray://host:10001``, ``host:6379``, ``auto``);
            None connects to the Ray this process already started, else starts a
            local one (as many CPUs as this machine, or ``workers``).
        workers: how many actors (default, and at most: the cluster's CPUs; at
            most one per image).
        max_attempts: tries per image before it is reported as lost
            (stage "worker"); each failure replaces the worker it ran on.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, max_attempts: int = 3) -> None:
        super().__init__()
        if workers is not None and workers < 1:
            raise ExecutorError(f"--workers must be at least 1, got {workers}")
        self.address, self.workers, self.max_attempts = address, workers, max(1, int(max_attempts))
        self.actors: list[Any] = []  # the live actor handles (tests kill them)
        self._started_ray = False
        self._actor_cls: Any = None

    # -- the cluster -----------------------------------------------------------
    def _ray(self):
        try:
            import ray
        except ImportError:
            raise ExecutorError("the ray executor needs Ray: pip install 'posekit[ray]'") from None
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                      "configure_logging": False}
            if self.address is None:
                kwargs["num_cpus"] = self.workers or os.cpu_count() or 1
            else:
                _check_reachable(self.address)
            try:
                ray.init(address=self.address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = self.address or "a local Ray"
                raise ExecutorError(f"cannot start or reach {where}: {exc}") from None
            self._started_ray = True
        return ray

    def _new_actor(self, ray, spec: dict[str, Any], shipped_ref: Any = None) -> Any:
        """A worker actor (1 CPU), installed with ``shipped_ref`` when given.

        Ray does not restart it: a dead one is replaced by :meth:`_replace`.
        """
        if self._actor_cls is None:
            self._actor_cls = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(PipelineWorker)
        actor = self._actor_cls.remote(spec)
        if shipped_ref is not None:
            actor.install.remote(shipped_ref)  # runs before any task submitted after it
        return actor

    def _install(self, ray, shipped_ref: Any) -> None:
        """Install the shipped state in every actor; ExecutorError when one cannot start."""
        try:
            ray.get([a.install.remote(shipped_ref) for a in self.actors])
        except ray.exceptions.RayError as exc:
            raise ExecutorError(f"ray workers failed to set up the pipeline: {_short(exc)}") from None

    # -- running -----------------------------------------------------------------
    def run(self, split, pipeline, tasks, *, keep_hyps=False):
        t0 = time.perf_counter()
        ray = self._ray()
        spec = worker_spec(split, pipeline)
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        n = min(self.workers or cpus, cpus, len(tasks)) or 1  # more 1-CPU actors than CPUs would never start
        self.actors = [self._new_actor(ray, spec) for _ in range(n)]  # they import while the driver sets up
        try:
            pipeline.setup(split)  # once, here: what it builds goes to every worker
            shipped = {"models": split.models,
                       "states": {k: p.export_state() for k, p in pipeline.plugins.items()}}
            shipped_ref = ray.put(shipped)
            self._install(ray, shipped_ref)
            self.startup_seconds = time.perf_counter() - t0
            yield from self._schedule(ray, spec, shipped_ref, tasks, keep_hyps)
        finally:
            for actor in self.actors:
                ray.kill(actor, no_restart=True)
            self.actors = []
            if self._started_ray:
                ray.shutdown()
                self._started_ray = False

    def _schedule(self, ray, spec, shipped_ref, tasks: Sequence[Task], keep_hyps: bool) -> Iterator[ImageResult]:
        """One task per actor at a time; results as they complete; lost tasks resubmitted."""
        queue = deque(tasks)
        attempts: dict[tuple[int, int], int] = {}
        running: dict[Any, tuple[Task, int]] = {}  # object ref -> (task, actor slot)
        idle = list(range(len(self.actors)))
        while queue or running:
            while queue and idle:
                slot = idle.pop()
                task = queue.popleft()
                running[self.actors[slot].process.remote(task[0], list(task[1]), keep_hyps)] = (task, slot)
            (ref,), _ = ray.wait(list(running), num_returns=1)
            task, slot = running.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayError as exc:
                self._replace(ray, slot, spec, shipped_ref)
                lost = self._lost(task, attempts, _short(exc), queue.appendleft)
                if lost is not None:
                    yield lost
                idle.append(slot)
                continue
            idle.append(slot)
            yield result

    def _replace(self, ray, slot: int, spec, shipped_ref) -> None:
        """A fresh actor in ``slot`` (the old one died or misbehaved)."""
        try:
            ray.kill(self.actors[slot], no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass
        self.actors[slot] = self._new_actor(ray, spec, shipped_ref)


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast (ExecutorError) when a ``host:port`` cluster address does not accept connections.

    Ray itself waits minutes for an unreachable head node. ``auto`` and
    addresses without a port are left to Ray.
    """
    import socket

    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ExecutorError(f"cannot reach the Ray cluster at {address}: {exc}; start it with `ray start --head` "
                            "or leave --address out for a local Ray") from None


def _short(exc: BaseException) -> str:
    """One line for an error: a remote task's own exception, else the first line (Ray's carry tracebacks)."""
    import re

    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def make_executor(name: str, address: str | None = None, workers: int | None = None) -> Executor:
    """The executor called ``name`` ("local", "processes" or "ray")."""
    if name == "local":
        if address is not None or workers is not None:
            raise ExecutorError("--address and --workers go with --executor ray or processes")
        return LocalExecutor()
    if name == "processes":
        if address is not None:
            raise ExecutorError("--address goes with --executor ray")
        return ProcessExecutor(workers=workers)
    if name == "ray":
        return RayExecutor(address=address, workers=workers)
    raise ExecutorError(f"unknown executor {name!r}; use local, processes or ray")
