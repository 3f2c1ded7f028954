"""The process executor: N local processes give the local file; a dying worker process is retried."""
from __future__ import annotations

import pytest

from posekit.datasets import BopDataset
from posekit.executors import ExecutorError, ProcessExecutor, make_executor
from posekit.pipeline import Pipeline, run_split
from tests.test_ray import PPF, check_state_shipped_to_two_workers, counting, log_lines, same_rows
from tests.test_robustness import expected_rows, got_rows, install_fakes


@pytest.fixture
def fakes(plugin_site):
    install_fakes(plugin_site)
    return plugin_site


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
