"""The Ray executor: same file as the local one, state shipped once, lost workers tolerated.

A local Ray with 2 CPUs is started once for this module; tests are skipped when
Ray is not installed (``pip install posekit[ray]``).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from posekit.datasets import BopDataset
from posekit.executors import ExecutorError, LocalExecutor, RayExecutor, make_executor
from posekit.pipeline import Pipeline
from posekit.runner import run_split

from tests._helpers import (
    PPF,
    check_state_shipped_to_two_workers,
    counting,
    empty_registry,
    expected_rows,
    got_rows,
    log_lines,
    same_rows,
)

ray = pytest.importorskip("ray")



# These two run first, before this module's Ray starts: they need no Ray in this process.
def test_an_unreachable_cluster_is_an_error_naming_it(tiny_lmo, tmp_path, capsys):
    import socket

    from posekit.cli import main as cli_main

    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    if ray.is_initialized():
        pytest.skip("this process is connected to a Ray already")
    with pytest.raises(SystemExit) as exc:
        cli_main(["run", "--dataset", str(tiny_lmo), "--registry", empty_registry(tmp_path), "--detector", "oracle",
                  "--executor", "ray",
                  "--address", f"127.0.0.1:{port}", "--out", str(tmp_path / "o.csv"), "--quiet"])
    assert exc.value.code == 2
    assert f"error: cannot reach the Ray cluster at 127.0.0.1:{port}" in capsys.readouterr().err


@pytest.mark.slow
def test_without_address_a_local_ray_is_started_and_stopped(fakes, tiny_lmo, tmp_path):
    if ray.is_initialized():
        pytest.skip("this process is connected to a Ray already")
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    summary = run_split(ds, "test", Pipeline(counting(tmp_path / "c.log")), tmp_path / "ray.csv", progress=False,
                        executor=RayExecutor(workers=2))
    assert got_rows(tmp_path / "ray.csv") == expected_rows(split, split.target_keys())
    assert summary.n_images == 3 and summary.startup_seconds > 0 and not ray.is_initialized()


@pytest.fixture(scope="module")
def ray_cluster():
    ctx = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ctx
    ray.shutdown()


@pytest.mark.slow
def test_ray_gives_the_local_file_with_ppf_tables_shipped(ray_cluster, tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    run_split(ds, "test", Pipeline(PPF), tmp_path / "local.csv", progress=False)
    done = []
    summary = run_split(ds, "test", Pipeline(PPF), tmp_path / "ray.csv", progress=False,
                        executor=RayExecutor(workers=2), on_image=lambda key, hyps: done.append((key, len(hyps))))
    assert same_rows(tmp_path / "local.csv", tmp_path / "ray.csv") > 0
    assert summary.executor == "ray" and summary.n_images == 3 and not summary.skipped and summary.retried == 0
    assert sorted(k for k, _ in done) == ds.split("test").target_keys()  # on_image once per image, with hypotheses
    assert sum(n for _, n in done) == summary.n_rows


def test_state_is_built_once_and_every_image_done_once(ray_cluster, fakes, tiny_lmo, tmp_path):
    split, estimates = check_state_shipped_to_two_workers(tiny_lmo, RayExecutor(workers=2), tmp_path)
    assert sorted((int(e[1]), int(e[2])) for e in estimates) == split.target_keys()


def test_two_pipelines_interleaved_on_ray_workers(ray_cluster, fakes, tiny_lmo, tmp_path):
    """run_splits over Ray: every actor holds both pipelines, each built once on the driver; both files complete."""
    from posekit.runner import run_splits

    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    logs = [tmp_path / "a.log", tmp_path / "b.log"]
    summaries = run_splits(ds, "test", [(Pipeline(counting(log)), log.with_suffix(".csv")) for log in logs],
                           progress=False, executor=RayExecutor(workers=2))
    for log, summary in zip(logs, summaries):
        assert got_rows(log.with_suffix(".csv")) == expected_rows(split, split.target_keys())
        assert summary.executor == "ray" and summary.n_images == 3 and not summary.skipped
        built, estimates = log_lines(log, "built"), log_lines(log, "estimate")
        assert len(built) == 1 and built[0][1] == str(os.getpid())
        assert sorted((int(e[1]), int(e[2])) for e in estimates) == split.target_keys()


def test_a_worker_dying_in_a_task_is_retried_on_a_fresh_worker(ray_cluster, fakes, tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    crash = split.target_keys()[1]
    log = tmp_path / "calls.log"
    summary = run_split(ds, "test", Pipeline(counting(log, crash_im=crash[1], crash_times=1)), tmp_path / "ray.csv",
                        progress=False, executor=RayExecutor(workers=2))
    assert got_rows(tmp_path / "ray.csv") == expected_rows(split, split.target_keys())
    assert summary.retried == 1 and not summary.skipped and summary.n_images == 3
    assert "1 task retried after worker failures (ray executor)" in summary.lines()
    tries = [e[3] for e in log_lines(log, "estimate") if (int(e[1]), int(e[2])) == crash]
    assert len(tries) == 2 and tries[0] != tries[1]  # the second try ran in another process


def test_an_image_that_always_kills_its_worker_is_reported_and_retried_next_run(ray_cluster, fakes, tiny_lmo,
                                                                                tmp_path):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    keys = split.target_keys()
    log = tmp_path / "calls.log"
    out = tmp_path / "ray.csv"
    combo = counting(log, crash_im=keys[0][1], crash_times=2)
    summary = run_split(ds, "test", Pipeline(combo), out, progress=False,
                        executor=RayExecutor(workers=2, max_attempts=2))
    assert got_rows(out) == expected_rows(split, keys, skip={keys[0]})
    assert [(s.key, s.stage, s.reason) for s in summary.skipped] == [(keys[0], "worker", "worker lost")]
    assert "lost 2 times with its worker" in summary.skipped[0].error and summary.retried == 1
    again = run_split(ds, "test", Pipeline(combo), out, progress=False, executor=RayExecutor(workers=2))
    assert again.n_images == 1 and got_rows(out) == expected_rows(split, keys)  # third try: the fault is gone


def test_a_worker_killed_from_outside_mid_run_is_replaced(ray_cluster, fakes, tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    keys = split.target_keys()
    log = tmp_path / "c.log"
    killed = []

    def kill_one(key, hyps):  # after the first image: the worker stuck on the first task is killed
        if killed:
            return
        for _ in range(600):
            stuck = [e[3] for e in log_lines(log, "estimate") if (int(e[1]), int(e[2])) == keys[0]]
            if stuck:
                break
            time.sleep(0.1)
        os.kill(int(stuck[0]), signal.SIGKILL)
        killed.append(int(stuck[0]))

    summary = run_split(ds, "test", Pipeline(counting(log, hang_im=keys[0][1])), tmp_path / "ray.csv",
                        progress=False, executor=RayExecutor(workers=2), on_image=kill_one)
    assert got_rows(tmp_path / "ray.csv") == expected_rows(split, keys)
    assert killed and summary.n_images == 3 and not summary.skipped and summary.retried == 1
    tries = [e[3] for e in log_lines(log, "estimate") if (int(e[1]), int(e[2])) == keys[0]]
    assert len(tries) == 2 and int(tries[0]) == killed[0] and tries[1] != tries[0]


def test_workers_that_cannot_set_up_stop_the_run_with_an_error(ray_cluster, fakes, tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    out = tmp_path / "ray.csv"
    with pytest.raises(ExecutorError, match="ray workers failed to set up: .*cannot install"):
        run_split(ds, "test", Pipeline(counting(tmp_path / "c.log", fail_import=True)), out, progress=False,
                  executor=RayExecutor(workers=2))
    assert not out.exists()


@pytest.mark.slow
def test_cli_executor_ray_connects_to_a_cluster(ray_cluster, tiny_lmo, tmp_path):
    ref = tmp_path / "local.csv"
    run_split(BopDataset(tiny_lmo), "test", Pipeline(PPF), ref, progress=False)
    out = tmp_path / "cli.csv"
    cmd = [sys.executable, "-m", "posekit.cli", "run", "--dataset", str(tiny_lmo), "--registry",
           empty_registry(tmp_path), "--detector", "oracle", "--pose", "ppf-masked", "--param",
           "pose.ref_stride=8", "--param", "pose.icp_iterations=6", "--executor", "ray", "--address",
           ray_cluster.address_info["address"], "--workers", "2", "--out", str(out), "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert ", ray executor" in proc.stderr and "3 images processed" in proc.stdout
    same_rows(ref, out)


@pytest.mark.slow
def test_driver_sigkilled_mid_run_resumes_to_the_same_file(ray_cluster, tiny_lmo, tmp_path):
    import signal
    import time

    ref = tmp_path / "local.csv"
    run_split(BopDataset(tiny_lmo), "test", Pipeline(PPF), ref, progress=False)
    out = tmp_path / "killed.csv"
    journal = tmp_path / "killed.csv.partial"
    cmd = [sys.executable, "-m", "posekit.cli", "run", "--dataset", str(tiny_lmo), "--registry",
           empty_registry(tmp_path), "--detector", "oracle", "--pose", "ppf-masked", "--param",
           "pose.ref_stride=8", "--param", "pose.icp_iterations=6", "--executor", "ray", "--address",
           ray_cluster.address_info["address"], "--workers", "2", "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 180
    while time.time() < deadline and not (journal.exists() and "#done" in journal.read_text()):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert journal.exists() and not out.exists()
    first = journal.read_text().count("#done")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    left = 3 - first
    assert f"{left} image{'' if left == 1 else 's'} processed, {first} already done" in proc.stdout
    same_rows(ref, out)


def test_executor_choice_and_its_errors():
    assert isinstance(make_executor("local"), LocalExecutor)
    assert isinstance(make_executor("ray", workers=2), RayExecutor)
    with pytest.raises(ExecutorError, match="go with --executor ray"):
        make_executor("local", workers=2)
    with pytest.raises(ExecutorError, match="at least 1"):
        RayExecutor(workers=0)


def test_map_runs_any_task_function_with_per_worker_state(ray_cluster, tmp_path):
    from tests import _executor_tasks as tasks_mod

    executor = RayExecutor(workers=2)
    tasks = [("add", 1, ""), ("raise", 2, ""), ("die", 3, str(tmp_path / "died")), ("add", 4, "")]
    by = {o.index: o for o in executor.map(tasks_mod.add, tasks, init=tasks_mod.start, init_args=(100,))}
    assert sorted(by) == [0, 1, 2, 3]
    assert [by[i].result()[0] for i in (0, 2, 3)] == [101, 103, 104]
    assert isinstance(by[1].error, ValueError) and "bad task 2" in str(by[1].error)
    assert by[2].attempts == 2 and executor.retried >= 1 and os.getpid() not in {by[0].value[1], by[3].value[1]}


def test_a_ray_worker_keeps_every_library_to_one_thread(ray_cluster):
    """A 1-CPU actor: torch, OpenCV, posekit's budget and every BLAS / OpenMP pool at one thread each."""
    from tests import _executor_tasks as tasks_mod

    (outcome,) = RayExecutor(workers=1).map(tasks_mod.threads, [0], init=tasks_mod.start, init_args=(0,))
    assert outcome.result() == (1, 1, 1, 1)
