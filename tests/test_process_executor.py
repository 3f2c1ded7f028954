"""The process executor: N local processes give the local file; a dying worker process is retried."""
from __future__ import annotations

import os

import pytest

from posekit.datasets import BopDataset
from posekit.executors import ExecutorError, ProcessExecutor, make_executor
from posekit.pipeline import Pipeline
from posekit.runner import run_split

from tests._helpers import PPF, check_state_shipped_to_two_workers, counting, expected_rows, got_rows, log_lines, same_rows


@pytest.mark.slow
def test_two_processes_give_the_local_file(tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    run_split(ds, "test", Pipeline(PPF), tmp_path / "local.csv", progress=False)
    summary = run_split(ds, "test", Pipeline(PPF), tmp_path / "proc.csv", progress=False,
                        executor=ProcessExecutor(workers=2))
    assert same_rows(tmp_path / "local.csv", tmp_path / "proc.csv") > 0
    assert summary.executor == "processes" and summary.n_images == 3 and not summary.skipped


def test_state_is_built_on_the_driver_and_images_run_in_workers(fakes, tiny_lmo, tmp_path):
    check_state_shipped_to_two_workers(tiny_lmo, ProcessExecutor(workers=2), tmp_path)


def test_a_worker_process_dying_is_retried_in_a_fresh_pool(fakes, tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    crash = split.target_keys()[1]
    log = tmp_path / "calls.log"
    summary = run_split(ds, "test", Pipeline(counting(log, crash_im=crash[1], crash_times=1)), tmp_path / "p.csv",
                        progress=False, executor=ProcessExecutor(workers=2))
    assert got_rows(tmp_path / "p.csv") == expected_rows(split, split.target_keys())
    assert summary.retried >= 1 and not summary.skipped and summary.n_images == 3
    tries = [e[3] for e in log_lines(log, "estimate") if (int(e[1]), int(e[2])) == crash]
    assert len(tries) == 2 and tries[0] != tries[1]


def test_make_executor_names():
    assert isinstance(make_executor("processes", workers=2), ProcessExecutor)
    with pytest.raises(ExecutorError, match="--address goes with --executor ray"):
        make_executor("processes", address="auto")
    with pytest.raises(ExecutorError, match="at least 1"):
        ProcessExecutor(workers=0)


# -- any task function: Executor.map -------------------------------------------------------------------
from posekit.executors import LocalExecutor, TaskOutcome, WorkerLost

from tests import _executor_tasks as tasks_mod


def _tasks(tmp_path):
    return [("add", 1, ""), ("raise", 2, ""), ("die", 3, str(tmp_path / "died")), ("add", 4, "")]


def _check_outcomes(outcomes: list[TaskOutcome], n: int) -> None:
    by = {o.index: o for o in outcomes}
    assert sorted(by) == list(range(n))
    assert by[0].result()[0] == 101 and by[3].result()[0] == 104
    assert isinstance(by[1].error, ValueError) and "bad task 2" in str(by[1].error)
    with pytest.raises(ValueError, match="bad task 2"):
        by[1].result()


def test_map_runs_tasks_with_per_worker_state_in_processes(tmp_path):
    executor = ProcessExecutor(workers=2)
    outcomes = list(executor.map(tasks_mod.add, _tasks(tmp_path), init=tasks_mod.start, init_args=(100,)))
    _check_outcomes(outcomes, 4)
    by = {o.index: o for o in outcomes}
    assert by[2].result()[0] == 103 and by[2].attempts == 2 and executor.retried >= 1  # lost once, retried
    pids = {o.value[1] for o in outcomes if o.ok}
    assert os.getpid() not in pids


def test_map_gives_up_a_task_that_always_kills_its_worker(tmp_path):
    executor = ProcessExecutor(workers=1, max_attempts=2)
    outcomes = list(executor.map(tasks_mod.add, [("always-die", 0, ""), ("add", 1, "")], init=tasks_mod.start,
                                 init_args=lambda: (10,)))
    by = {o.index: o for o in outcomes}
    assert by[1].result()[0] == 11
    assert by[0].lost.startswith("lost 2 times with its worker") and by[0].attempts == 2
    with pytest.raises(WorkerLost, match="task 0 lost 2 times"):
        by[0].result()


def _double(state, task):
    return task * 2


class _PoolThatBreaksOnSubmit:
    """A stand-in pool that runs tasks at once; ``break_at``: the submit that finds it broken (a worker died
    between the driver's wait and that submit, which CI once hit)."""

    def __init__(self, break_at: int | None) -> None:
        self.break_at, self.submits, self.shut = break_at, 0, False

    def submit(self, fn, *args):
        from concurrent.futures import Future
        from concurrent.futures.process import BrokenProcessPool

        self.submits += 1
        if self.submits == self.break_at:
            raise BrokenProcessPool("A child process terminated abruptly")
        fut = Future()
        fut.set_result(fn(*args))
        return fut

    def shutdown(self, wait=True, cancel_futures=False):
        self.shut = True


def test_a_pool_found_broken_at_submit_is_replaced_and_no_task_is_lost():
    pools: list[_PoolThatBreaksOnSubmit] = []

    class Flaky(ProcessExecutor):
        def _pool(self, n, initargs):
            pools.append(_PoolThatBreaksOnSubmit(break_at=2 if not pools else None))
            return pools[-1]

    outcomes = list(Flaky(workers=1).map(_double, [1, 2, 3]))
    assert sorted((o.index, o.result(), o.attempts) for o in outcomes) == [(0, 2, 1), (1, 4, 1), (2, 6, 1)]
    assert len(pools) == 2 and pools[0].shut and pools[0].submits == 2 and pools[1].submits == 2


def test_map_runs_here_with_the_local_executor(tmp_path):
    tasks = [t for t in _tasks(tmp_path) if t[0] != "die"] + [("add", 5, "")]
    outcomes = list(LocalExecutor().map(tasks_mod.add, tasks, init=tasks_mod.start, init_args=(100,)))
    assert [o.index for o in outcomes] == [0, 1, 2, 3]
    assert outcomes[0].value[1] == os.getpid() and [o.value[2] for o in outcomes if o.ok] == [1, 3, 4]
    assert isinstance(outcomes[1].error, ValueError)


def test_a_one_thread_worker_keeps_every_library_to_one_thread():
    """torch, OpenCV, what ONNX Runtime and open3d are given (posekit.threads.budget) and every BLAS / OpenMP
    pool agree: two one-thread workers on two cores do not start a pool per core each (numpy's OpenBLAS kept 2)."""
    outcomes = list(ProcessExecutor(workers=1, threads=1).map(tasks_mod.threads, [0], init=tasks_mod.start,
                                                               init_args=(0,)))
    assert outcomes[0].result() == (1, 1, 1, 1)
    outcomes = list(ProcessExecutor(workers=1, threads=2).map(tasks_mod.threads, [0], init=tasks_mod.start,
                                                               init_args=(0,)))
    assert outcomes[0].result() == (2, 2, 2, 2)


def test_large_worker_state_goes_through_a_file_that_is_removed(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    blob = b"x" * 300_000  # beyond a pipe's buffer: not written into the spawn pipe
    outcomes = list(ProcessExecutor(workers=2).map(tasks_mod.add, [("add", 1, ""), ("add", 2, "")],
                                                   init=tasks_mod.start_big, init_args=(blob,)))
    assert sorted(o.result()[0] for o in outcomes) == [300_001, 300_002]
    assert not list(tmp_path.glob("posekit-worker-*"))


UNGUARDED = """
import sys
sys.path[:0] = {path!r}
from posekit.executors import ProcessExecutor
from tests import _executor_tasks as t
out = list(ProcessExecutor(workers=1, max_attempts=2).map(t.add, [("add", 1, "")], init=t.start_big,
                                                         init_args=(b"x" * 300_000,)))
print("lost:", out[0].lost)
"""


def test_a_script_without_a_main_guard_fails_fast_and_says_why(tmp_path):
    """Spawned workers import the main script: without `if __name__ == "__main__":` each would start the job
    again. The worker says so and dies; the driver reports the task lost (it used to hang, writing a large
    state into the pipe of a worker that had died)."""
    import subprocess
    import sys
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])
    script = tmp_path / "unguarded.py"
    script.write_text(UNGUARDED.format(path=[root] + [p for p in sys.path if p]))
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "lost: lost 2 times with its worker" in proc.stdout
    assert 'must sit under `if __name__ == "__main__":`' in proc.stderr and str(script) in proc.stderr
