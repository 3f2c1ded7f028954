"""Where work runs: here, over local processes, or over a Ray cluster.

Two levels, the second built on the first.

**Any task function** (:meth:`Executor.map`): run ``fn(state, task)`` for every
task, where ``state`` is what ``init(*init_args)`` returned once in the worker
that runs it (per-worker initial state: imported modules, a model set up,
thread limits), and yield one :class:`TaskOutcome` per task, in the order they
finish::

    from posekit.executors import ProcessExecutor

    def start(dataset_root):              # once per worker process
        return {"dataset": BopDataset(dataset_root)}

    def train_one(state, candidate):      # once per task, in some worker
        return train(state["dataset"], candidate)

    executor = ProcessExecutor(workers=2, threads=1)
    for outcome in executor.map(train_one, candidates, init=start, init_args=(root,)):
        print(outcome.index, outcome.result())  # result() re-raises the task's error

Rules of the API:

* ``fn`` and ``init`` must be picklable (module-level functions or classes) and
  so must tasks, ``init_args`` and results, for :class:`ProcessExecutor` and
  :class:`RayExecutor`; :class:`LocalExecutor` runs them here as they are.
* ``init_args`` may be a zero-argument callable returning the tuple: the
  executor calls it on the driver *after* launching its workers, so that the
  driver's own preparation (a pipeline's setup) overlaps the workers' start.
  ``preload`` names modules each worker imports as soon as it starts (torch,
  a plugin's module), for the same reason.
* An exception raised by ``fn`` is that task's :attr:`TaskOutcome.error` (the
  others go on); it is not retried.
* A task whose worker is lost (the process died: killed, out of memory; the
  node went away) is resubmitted to a fresh worker up to ``max_attempts``
  times in all; after that its outcome has :attr:`TaskOutcome.lost` set, and
  :meth:`TaskOutcome.result` raises :class:`WorkerLost`. :attr:`Executor.retried`
  counts the resubmissions.
* An ``init`` that raises is an :class:`ExecutorError` from ``map`` for the
  Ray executor (no worker can start); in a process pool it breaks the pool
  and the tasks end as lost after their tries.
* Closing the iterator (or leaving the loop) stops the workers.
* :attr:`Executor.startup_seconds`: seconds of the last ``map`` before the
  first task could run (``init_args``' callable, starting workers).

**Images of a split** (:meth:`Executor.run_many`, what
:func:`posekit.runner.run_split` and :func:`~posekit.runner.run_splits` use:
one or several pipelines in one pool, their images in the order given): the
task function is :func:`posekit.pipeline.process_image`, the per-worker state
the pipelines set up on the split. Distributed executors set the pipeline up once on the driver and
ship the object models and the plugins'
:meth:`~posekit.interfaces.Plugin.export_state` (PPF tables) to every worker,
which reads its own frames from the dataset folder (a filesystem all nodes
share). A plugin that raises on an image is that image's
:class:`~posekit.pipeline.Skipped`, not a retry.

* :class:`LocalExecutor`: here, one task after the other, in task order.
* :class:`ProcessExecutor`: over N processes of this machine, ``threads`` CPU
  threads each (on a small machine this beats one process with N threads: the
  torch stages of one image do not keep several cores busy).
* :class:`RayExecutor`: over a Ray cluster (``pip install posekit[ray]``), one
  actor of 1 CPU per worker. Ray is imported only inside its methods.

This module depends on the worker side of a run (:mod:`posekit.pipeline`) only.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .datasets import BopDataset
from .errors import PosekitError

if TYPE_CHECKING:  # pragma: no cover
    from .datasets import BopSplit
    from .pipeline import ImageResult, Pipeline
    from .types import ObjectModel

__all__ = [
    "Executor",
    "ExecutorError",
    "LocalExecutor",
    "PipelineWorker",
    "ProcessExecutor",
    "RayExecutor",
    "TaskOutcome",
    "WorkerLost",
    "make_executor",
    "worker_spec",
]

#: One image task: the pipeline's index, an image key and its target obj_ids (empty: every object).
Task = tuple[int, tuple[int, int], Sequence[int]]


class ExecutorError(PosekitError):
    """An executor cannot start (Ray missing, cluster unreachable, workers failing to start)."""


class WorkerLost(RuntimeError):
    """A task's worker died more often than the executor retries it."""


@dataclass
class TaskOutcome:
    """What became of one task of :meth:`Executor.map`.

    Attributes:
        index: the task's position in the ``tasks`` given to ``map``.
        task: the task itself.
        value: what ``fn`` returned (None on error or loss).
        error: the exception ``fn`` raised, or None.
        lost: why the task was given up after its worker died ``attempts`` times ("" if not).
        attempts: how many times the task was started.
    """

    index: int
    task: Any
    value: Any = None
    error: BaseException | None = None
    lost: str = ""
    attempts: int = 1

    @property
    def ok(self) -> bool:
        return self.error is None and not self.lost

    def result(self) -> Any:
        """``value``; raises ``error``, or :class:`WorkerLost` for a lost task."""
        if self.error is not None:
            raise self.error
        if self.lost:
            raise WorkerLost(f"task {self.index} {self.lost}")
        return self.value


def _resolve_args(init_args: tuple | Callable[[], tuple]) -> tuple:
    return tuple(init_args() if callable(init_args) else init_args)


def _preload(modules: Sequence[str]) -> None:
    for name in modules:
        importlib.import_module(name)


def _limit_threads(threads: int) -> None:
    """One worker's CPU threads (set before torch or numpy start their pools)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    # The variables reach only libraries loaded from now on. A spawned worker has imported numpy already (the
    # main module's imports), and numpy's OpenBLAS then kept one thread per core: two one-thread workers ran four
    # busy threads in every matrix product (the featurepoint verifier's descriptor distances).
    from threadpoolctl import threadpool_limits

    threadpool_limits(threads)
    if "torch" in sys.modules or importlib.util.find_spec("torch") is not None:
        import torch

        torch.set_num_threads(threads)
    try:
        import cv2
    except ImportError:
        return
    cv2.setNumThreads(threads)  # OpenCV's own pool (SIFT, resizing): one thread per core otherwise


class Executor(ABC):
    """Runs tasks (:meth:`map`) or the images of a split (:meth:`run_many`); results as they finish."""

    #: Short name for summaries ("local", "processes", "ray").
    name: str = ""
    #: Whether tasks run in this process (no pickling, nothing shipped).
    in_process: bool = False
    #: Tries per task before a task lost with its worker is given up (distributed executors).
    max_attempts: int = 1

    def __init__(self) -> None:
        #: Tasks resubmitted after a worker failure (over all runs of this executor).
        self.retried = 0
        #: Seconds of the last map/run spent before the first task could run.
        self.startup_seconds = 0.0

    @abstractmethod
    def map(self, fn: Callable[[Any, Any], Any], tasks: Sequence[Any], *, init: Callable[..., Any] | None = None,
            init_args: tuple | Callable[[], tuple] = (), preload: Sequence[str] = ()) -> Iterator[TaskOutcome]:
        """Yield one :class:`TaskOutcome` per task of ``fn(state, task)``, as each finishes.

        Args:
            fn: the task function; ``state`` is ``init(*init_args)`` of its worker (None without ``init``).
            tasks: the tasks.
            init: builds a worker's state, once per worker.
            init_args: its arguments, or a callable returning them, called on the driver once
                the workers are launched.
            preload: modules each worker imports when it starts.
        """

    def _give_up_or_retry(self, index: int, attempts: dict[int, int], error: str,
                          requeue: Callable[[int], None]) -> str | None:
        """Task ``index`` lost with its worker: requeue it (None), or after ``max_attempts`` tries why it is lost."""
        attempts[index] = attempts.get(index, 0) + 1
        if attempts[index] < self.max_attempts:
            self.retried += 1
            requeue(index)
            return None
        return f"lost {attempts[index]} times with its worker; last: {error}"

    # -- images of a split ---------------------------------------------------------------
    def run_many(self, split: BopSplit, pipelines: Sequence[Pipeline], tasks: Sequence[Task], *,
                 keep_hyps: bool = False) -> Iterator[tuple[int, ImageResult]]:
        """Yield (i, :class:`~posekit.pipeline.ImageResult`) per image task, as each finishes.

        Every worker holds all ``pipelines`` (not yet set up on ``split``); task
        (i, key, target obj_ids) is an image for ``pipelines[i]``. Tasks start in
        the order given, so interleaving the pipelines' images (image by image) has
        them measured under the same load, which a host's drift would otherwise skew.
        ``keep_hyps``: results carry their hypotheses (for ``on_image``).
        """
        from .pipeline import ImageResult, Skipped

        pipelines = list(pipelines)
        image_tasks = [(int(i), tuple(k), list(o), keep_hyps) for i, k, o in tasks]
        if self.in_process:
            init, init_args, preload = _LocalImages, (split, *pipelines), ()
        else:
            specs = [worker_spec(split, p) for p in pipelines]

            def init_args() -> tuple:  # on the driver, while the workers start
                parts = []
                for spec, pipeline in zip(specs, pipelines):
                    pipeline.setup(split)
                    parts.append((spec, {"models": split.models,
                                         "states": {k: p.export_state() for k, p in pipeline.plugins.items()}}))
                return tuple(parts)

            init, preload = _PipelineWorkers, tuple(sorted({m for p in pipelines for m in _plugin_modules(p)}))
        outcomes = self.map(_image_task, image_tasks, init=init, init_args=init_args, preload=preload)
        try:
            for out in outcomes:
                which, key = image_tasks[out.index][:2]
                if out.ok:
                    yield which, out.value
                elif out.lost:
                    yield which, ImageResult(key, skipped=Skipped(key, "worker", out.lost, reason="worker lost"))
                else:
                    err = out.error
                    if isinstance(err, (KeyboardInterrupt, MemoryError)):
                        raise err
                    yield which, ImageResult(key, skipped=Skipped(key, "worker", f"{type(err).__name__}: {err}",
                                                                  reason="worker error"))
        finally:
            outcomes.close()


def _plugin_modules(pipeline: Pipeline) -> tuple[str, ...]:
    """The modules of the pipeline's plugin classes (workers import them early)."""
    return tuple(sorted({type(p).__module__ for p in pipeline.plugins.values()}))


class _LocalImages:
    """The local executor's per-"worker" state: the driver's own pipelines, set up here."""

    def __init__(self, split: BopSplit, *pipelines: Pipeline) -> None:
        for pipeline in pipelines:
            pipeline.setup(split)
        self.split, self.pipelines = split, pipelines

    def process(self, which: int, key: tuple[int, int], obj_ids: Sequence[int], keep_hyps: bool) -> ImageResult:
        from .pipeline import process_image

        return process_image(self.split, self.pipelines[which], key, obj_ids, keep_hyps=keep_hyps)


def _image_task(state: Any, task: tuple) -> ImageResult:
    which, key, obj_ids, keep_hyps = task
    return state.process(which, tuple(key), obj_ids, keep_hyps)


class LocalExecutor(Executor):
    """In this process, one task after the other, in task order."""

    name = "local"
    in_process = True

    def map(self, fn, tasks, *, init=None, init_args=(), preload=()):
        t0 = time.perf_counter()
        _preload(preload)
        state = init(*_resolve_args(init_args)) if init is not None else None
        self.startup_seconds = time.perf_counter() - t0
        for index, task in enumerate(tasks):
            try:
                value = fn(state, task)
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # noqa: BLE001 - the task's outcome, as in a worker
                yield TaskOutcome(index, task, error=exc)
                continue
            yield TaskOutcome(index, task, value=value)


class _ShippedDataset(BopDataset):
    """A dataset whose object models came with the task (not read from models/ again)."""

    def __init__(self, root: str, models: dict[int, ObjectModel], models_folder: str | None = None) -> None:
        super().__init__(root, models_folder)
        self._shipped = models

    def models(self) -> dict[int, ObjectModel]:  # type: ignore[override]
        return self._shipped


class PipelineWorker:
    """The state of one distributed worker: a pipeline set up on the split.

    Built from plain values, so that any process can make one. ``spec``
    (:func:`worker_spec`): the dataset folder and split name, the combination
    and its overrides, the driver's ``sys.path`` (plugins it found) and
    POSEKIT_* settings. ``shipped`` = {"models": {obj_id: ObjectModel},
    "states": {kind: export_state()}} from the driver: the pipeline is set up
    without rebuilding what was shipped.
    """

    def __init__(self, spec: dict[str, Any], shipped: dict[str, Any]) -> None:
        for path in reversed(spec.get("sys_path", [])):
            if path not in sys.path:
                sys.path.insert(0, path)
        os.environ.update(spec.get("env", {}))
        from .pipeline import Pipeline

        self.spec = spec
        self.pipeline = Pipeline(spec["combination"], spec["overrides"])
        self.split = _ShippedDataset(spec["root"], shipped["models"], spec.get("models_folder")).split(spec["split"])
        for kind, plugin in self.pipeline.plugins.items():
            state = shipped["states"].get(kind)
            if state is not None:
                plugin.import_state(state)
        self.pipeline.setup(self.split)

    def process(self, key: tuple[int, int], obj_ids: Sequence[int], keep_hyps: bool) -> ImageResult:
        from .pipeline import process_image

        return process_image(self.split, self.pipeline, tuple(key), obj_ids, keep_hyps=keep_hyps)


class _PipelineWorkers:
    """A distributed worker's state for :meth:`Executor.run_many`: one :class:`PipelineWorker` per pipeline."""

    def __init__(self, *parts: tuple[dict[str, Any], dict[str, Any]]) -> None:
        self.workers = [PipelineWorker(spec, shipped) for spec, shipped in parts]

    def process(self, which: int, key: tuple[int, int], obj_ids: Sequence[int], keep_hyps: bool) -> ImageResult:
        return self.workers[which].process(key, obj_ids, keep_hyps)


def worker_spec(split: BopSplit, pipeline: Pipeline) -> dict[str, Any]:
    """What a :class:`PipelineWorker` in another process is built from (plain, picklable values)."""
    return {"root": str(split.dataset.root.resolve()), "models_folder": split.dataset.models_folder,
            "split": split.name,
            "combination": pipeline.combination, "overrides": pipeline.overrides,
            "sys_path": [p for p in sys.path if p], "env": _posekit_env()}


def _posekit_env() -> dict[str, str]:
    """The driver's POSEKIT_* settings (cache and store folders), for workers."""
    return {k: v for k, v in os.environ.items() if k.startswith("POSEKIT_")}


# -- local processes ----------------------------------------------------------------------
_STATE: Any = None


#: A spawned worker's start-up data travels through a pipe that the parent writes in full before the
#: child runs: beyond the pipe's buffer the parent blocks, and never returns if the child dies while
#: starting (multiprocessing keeps the pipe's read end open until the write is done). Bigger per-worker
#: state goes through a temporary file instead.
_INLINE_STATE_BYTES = 16_000

_MAIN_GUARD = ("a posekit worker process is running the main script {main!r} again while it starts: spawned "
               "workers import the main module, so code that runs posekit work (run, compare, select, an "
               "executor) must sit under `if __name__ == \"__main__\":` in a script")


def check_not_bootstrapping() -> None:
    """Raise :class:`ExecutorError` in a spawned worker that is still importing the main script.

    Without an ``if __name__ == "__main__":`` guard, each worker would start the whole job again (and its
    own workers); this says so at once, in the worker, instead.
    """
    import multiprocessing

    if getattr(multiprocessing.current_process(), "_inheriting", False):
        module = sys.modules.get("__mp_main__") or sys.modules.get("__main__")  # the script being re-run
        main = getattr(module, "__file__", None) or "__main__"
        raise ExecutorError(_MAIN_GUARD.format(main=str(main)))


class _StateFile:
    """A worker's ``(init, init_args)``, pickled to a file that the driver removes when the map ends."""

    def __init__(self, payload: bytes) -> None:
        import tempfile

        fd, self.path = tempfile.mkstemp(prefix="posekit-worker-", suffix=".pkl")
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)

    def __reduce__(self):
        return (_load_state_file, (self.path,))

    def remove(self) -> None:
        try:
            os.unlink(self.path)
        except OSError:
            pass


def _load_state_file(path: str) -> tuple:
    import pickle

    with open(path, "rb") as fh:
        return pickle.load(fh)


def _process_init(threads: int, sys_path: list[str], preload: Sequence[str], state: bytes | tuple) -> None:
    """Initialiser of a :class:`ProcessExecutor` worker: thread limits first, then the state.

    ``state``: pickled ``(init, init_args)``, or those two loaded already (from a :class:`_StateFile`).
    """
    import pickle

    global _STATE
    for path in reversed(sys_path):
        if path not in sys.path:
            sys.path.insert(0, path)
    _limit_threads(threads)
    _preload(preload)
    init, init_args = pickle.loads(state) if isinstance(state, bytes) else state
    _STATE = init(*init_args) if init is not None else None


def _process_call(fn: Callable, task: Any) -> Any:
    return fn(_STATE, task)


class ProcessExecutor(Executor):
    """Tasks spread over ``workers`` processes of this machine (``threads`` CPU threads each).

    A worker that dies (killed, out of memory) breaks the pool: a fresh pool
    takes the unfinished tasks, each up to ``max_attempts`` tries in all.
    """

    name = "processes"

    def __init__(self, workers: int | None = None, threads: int = 1, max_attempts: int = 3) -> None:
        super().__init__()
        if workers is not None and workers < 1:
            raise ExecutorError(f"--workers must be at least 1, got {workers}")
        self.workers = workers or os.cpu_count() or 1
        self.threads, self.max_attempts = max(1, int(threads)), max(1, int(max_attempts))

    def _pool(self, n: int, initargs: tuple):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        return ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_process_init, initargs=initargs)

    def map(self, fn, tasks, *, init=None, init_args=(), preload=()):
        import pickle
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        check_not_bootstrapping()
        tasks = list(tasks)
        if not tasks:
            return
        t0 = time.perf_counter()
        payload = pickle.dumps((init, _resolve_args(init_args)), protocol=pickle.HIGHEST_PROTOCOL)
        state_file = _StateFile(payload) if len(payload) > _INLINE_STATE_BYTES else None
        initargs = (self.threads, [p for p in sys.path if p], tuple(preload), state_file or payload)
        n = max(1, min(self.workers, len(tasks)))
        queue, attempts = deque(range(len(tasks))), {}
        pool = None
        try:
            pool = self._pool(n, initargs)
            self.startup_seconds = time.perf_counter() - t0
            running: dict[Any, int] = {}  # future -> task index; at most one per worker
            while queue or running:
                broken = [False]
                while queue and len(running) < n:  # only what the workers run: a broken pool loses no more
                    index = queue.popleft()
                    try:
                        running[pool.submit(_process_call, fn, tasks[index])] = index
                    except BrokenProcessPool:  # a worker died since the last wait: this task never started
                        queue.appendleft(index)
                        broken[0] = True
                        break
                if not broken[0]:
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    yield from self._collect(done, running, tasks, attempts, queue, broken)
                if broken[0]:
                    # the pool is gone: its other tasks end now too (a result, or broken: they go again)
                    done, _ = wait(running)
                    yield from self._collect(done, running, tasks, attempts, queue, broken)
                    pool.shutdown(wait=False, cancel_futures=True)
                    pool = self._pool(n, initargs)
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
            if state_file is not None:
                state_file.remove()

    def _collect(self, done, running: dict, tasks: list, attempts: dict, queue: deque,
                 broken: list) -> Iterator[TaskOutcome]:
        """Outcomes of the finished futures ``done`` (taken out of ``running``); a broken pool's are requeued."""
        from concurrent.futures.process import BrokenProcessPool

        for fut in done:
            index = running.pop(fut)
            tries = attempts.get(index, 0) + 1
            try:
                value = fut.result()
            except BrokenProcessPool as exc:
                broken[0] = True
                lost = self._give_up_or_retry(index, attempts, str(exc), queue.append)
                if lost is not None:
                    yield TaskOutcome(index, tasks[index], lost=lost, attempts=tries)
            except Exception as exc:  # noqa: BLE001 - the task raised: its outcome
                yield TaskOutcome(index, tasks[index], error=exc, attempts=tries)
            else:
                yield TaskOutcome(index, tasks[index], value=value, attempts=tries)


# -- Ray ------------------------------------------------------------------------------------
class _RayWorker:
    """A Ray actor's body: preloads modules when created, builds its state on :meth:`start`."""

    def __init__(self, sys_path: list[str], env: dict[str, str], preload: Sequence[str]) -> None:
        for path in reversed(sys_path):
            if path not in sys.path:
                sys.path.insert(0, path)
        os.environ.update(env)
        _limit_threads(1)  # one actor, one CPU: OpenCV and numpy's OpenBLAS otherwise take a thread per core
        _preload(preload)
        self.state: Any = None

    def start(self, init: Callable | None, init_args: tuple) -> int:
        """Build the state; returns the worker's process id."""
        self.state = init(*init_args) if init is not None else None
        return os.getpid()

    def call(self, fn: Callable, task: Any) -> Any:
        return fn(self.state, task)


class RayExecutor(Executor):
    """Tasks spread over a Ray cluster; one actor (1 CPU) per worker.

    Args:
        address: the cluster (``ray://host:10001``, ``host:6379``, ``auto``);
            None connects to the Ray this process already started, else starts a
            local one (as many CPUs as this machine, or ``workers``).
        workers: how many actors (default, and at most: the cluster's CPUs; at
            most one per task).
        max_attempts: tries per task before it is given up as lost; each
            failure replaces the worker it ran on.
        gpus: GPUs each actor asks Ray for (1 for tasks that train on ``cuda``; 0: none),
            which also caps the actors at the cluster's GPUs / ``gpus``.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, max_attempts: int = 3,
                 gpus: float = 0) -> None:
        super().__init__()
        if workers is not None and workers < 1:
            raise ExecutorError(f"--workers must be at least 1, got {workers}")
        self.address, self.workers, self.max_attempts = address, workers, max(1, int(max_attempts))
        self.gpus = float(gpus)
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

    def _new_actor(self, ray, boot: tuple, start: tuple | None = None) -> Any:
        """A worker actor (1 CPU), started with ``start`` = (init, init_args ref) when given.

        Ray does not restart it: a dead one is replaced by :meth:`_replace`.
        """
        if self._actor_cls is None:
            self._actor_cls = ray.remote(num_cpus=1, num_gpus=self.gpus, max_restarts=0,
                                         max_task_retries=0)(_RayWorker)
        actor = self._actor_cls.remote(*boot)
        if start is not None:
            actor.start.remote(*start)  # runs before any task submitted after it
        return actor

    # -- running -----------------------------------------------------------------
    def map(self, fn, tasks, *, init=None, init_args=(), preload=()):
        tasks = list(tasks)
        if not tasks:
            return
        t0 = time.perf_counter()
        ray = self._ray()
        boot = ([p for p in sys.path if p], _posekit_env(), tuple(preload))
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        n = min(self.workers or cpus, cpus, len(tasks)) or 1  # more 1-CPU actors than CPUs would never start
        if self.gpus:
            fit = int(ray.cluster_resources().get("GPU", 0) // self.gpus)
            if fit < 1:
                if self._started_ray:
                    ray.shutdown()
                    self._started_ray = False
                raise ExecutorError(f"the Ray cluster has no GPU for tasks asking {self.gpus:g} each; "
                                    "use --device cpu or add GPU nodes")
            n = min(n, fit)
        self.actors = [self._new_actor(ray, boot) for _ in range(n)]  # they import while the driver prepares
        try:
            start = (init, ray.put(_resolve_args(init_args)))
            try:
                ray.get([a.start.remote(*start) for a in self.actors])
            except ray.exceptions.RayError as exc:
                raise ExecutorError(f"ray workers failed to set up: {_short(exc)}") from None
            self.startup_seconds = time.perf_counter() - t0
            yield from self._schedule(ray, boot, start, fn, tasks)
        finally:
            for actor in self.actors:
                ray.kill(actor, no_restart=True)
            self.actors = []
            if self._started_ray:
                ray.shutdown()
                self._started_ray = False

    def _schedule(self, ray, boot, start, fn, tasks: list[Any]) -> Iterator[TaskOutcome]:
        """One task per actor at a time; outcomes as they complete; lost tasks resubmitted."""
        queue = deque(range(len(tasks)))
        attempts: dict[int, int] = {}
        running: dict[Any, tuple[int, int]] = {}  # object ref -> (task index, actor slot)
        idle = list(range(len(self.actors)))
        fn_ref = ray.put(fn)
        while queue or running:
            while queue and idle:
                slot = idle.pop()
                index = queue.popleft()
                running[self.actors[slot].call.remote(fn_ref, tasks[index])] = (index, slot)
            (ref,), _ = ray.wait(list(running), num_returns=1)
            index, slot = running.pop(ref)
            tries = attempts.get(index, 0) + 1
            try:
                value = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:  # the task raised; its worker is fine
                idle.append(slot)
                cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
                yield TaskOutcome(index, tasks[index], error=cause, attempts=tries)
                continue
            except ray.exceptions.RayError as exc:  # the worker died (actor or node lost)
                self._replace(ray, slot, boot, start)
                lost = self._give_up_or_retry(index, attempts, _short(exc), queue.appendleft)
                idle.append(slot)
                if lost is not None:
                    yield TaskOutcome(index, tasks[index], lost=lost, attempts=tries)
                continue
            idle.append(slot)
            yield TaskOutcome(index, tasks[index], value=value, attempts=tries)

    def _replace(self, ray, slot: int, boot, start) -> None:
        """A fresh actor in ``slot`` (the old one died or misbehaved)."""
        try:
            ray.kill(self.actors[slot], no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass
        self.actors[slot] = self._new_actor(ray, boot, start)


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


def make_executor(name: str, address: str | None = None, workers: int | None = None, threads: int = 1,
                  gpus: float = 0) -> Executor:
    """The executor called ``name`` ("local", "processes" or "ray"); ``gpus`` per Ray worker."""
    if name == "local":
        if address is not None or workers is not None:
            raise ExecutorError("--address and --workers go with --executor ray or processes")
        return LocalExecutor()
    if name == "processes":
        if address is not None:
            raise ExecutorError("--address goes with --executor ray")
        return ProcessExecutor(workers=workers, threads=threads)
    if name == "ray":
        return RayExecutor(address=address, workers=workers, gpus=gpus)
    raise ExecutorError(f"unknown executor {name!r}; use local, processes or ray")
