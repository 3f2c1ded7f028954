"""Training tasks on cuda ask Ray for one GPU each; a cluster without GPUs says so before any task starts."""
from __future__ import annotations

import pytest


def _task(state, x):
    return x


@pytest.mark.slow
def test_a_ray_executor_asking_for_gpus_needs_a_cluster_with_them():
    pytest.importorskip("ray")
    import ray

    from posekit.executors import ExecutorError, RayExecutor

    if ray.is_initialized():  # pragma: no cover - another test's cluster
        ray.shutdown()
    executor = RayExecutor(workers=1, gpus=1)
    try:
        with pytest.raises(ExecutorError, match="no GPU for tasks asking 1 each"):
            list(executor.map(_task, [1, 2]))
    finally:
        if ray.is_initialized():
            ray.shutdown()
    # Without GPUs asked for, the same executor runs the tasks.
    assert sorted(o.result() for o in RayExecutor(workers=1).map(_task, [1, 2])) == [1, 2]


def test_select_cli_asks_one_gpu_per_ray_worker_on_cuda(monkeypatch):
    from posekit import executors

    made = {}

    def fake(name, address=None, workers=None, threads=1, gpus=0):
        made.update(name=name, gpus=gpus)
        raise executors.ExecutorError("stop here")

    monkeypatch.setattr(executors, "make_executor", fake)
    monkeypatch.setattr("posekit.cli._common.check_cuda", lambda device: None)
    from click.testing import CliRunner

    from posekit.cli import cli

    res = CliRunner().invoke(cli, ["select", "--dataset", ".", "--executor", "ray", "--device", "cuda"])
    assert made == {"name": "ray", "gpus": 1} and "stop here" in str(res.exception or res.output)
