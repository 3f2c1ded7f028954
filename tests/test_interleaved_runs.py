"""run_splits: several pipelines on the same images, image by image in one pool, each file as run_split writes it."""
from __future__ import annotations

import json
import os

import pytest

from posekit.datasets import BopDataset
from posekit.errors import PosekitError
from posekit.executors import ProcessExecutor
from posekit.journal import ResultsJournal
from posekit.pipeline import Pipeline
from posekit.runner import run_split, run_splits

from tests._helpers import PPF, counting, expected_rows, got_rows, log_lines, same_rows


def _spy(monkeypatch, names):
    """Record (pipeline name, key) of every image the local executor processes, in order."""
    import posekit.pipeline as pipeline_module

    seen = []
    real = pipeline_module.process_image

    def spy(split, pipeline, key, obj_ids, **kw):
        seen.append((names[id(pipeline)], tuple(key)))
        return real(split, pipeline, key, obj_ids, **kw)

    monkeypatch.setattr(pipeline_module, "process_image", spy)
    return seen


def test_images_alternate_between_the_pipelines_and_each_file_is_complete(fakes, tiny_lmo, tmp_path, monkeypatch):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    keys = split.target_keys()
    a, b = Pipeline(counting(tmp_path / "a.log")), Pipeline(counting(tmp_path / "b.log"))
    seen = _spy(monkeypatch, {id(a): "a", id(b): "b"})
    summaries = run_splits(ds, "test", [(a, tmp_path / "a.csv"), (b, tmp_path / "b.csv")], progress=False)
    assert seen == [(name, k) for k in keys for name in ("a", "b")]
    for name, summary in zip("ab", summaries):
        assert got_rows(tmp_path / f"{name}.csv") == expected_rows(split, keys)
        assert summary.out == tmp_path / f"{name}.csv" and summary.n_images == len(keys) and not summary.skipped
        other = "b" if name == "a" else "a"
        assert summary.alongside == [str(tmp_path / f"{other}.csv")]
        record = json.loads((tmp_path / f"{name}.csv.run.json").read_text())
        assert record["last_run"]["alongside"] == [str(tmp_path / f"{other}.csv")]
        assert not ResultsJournal(tmp_path / f"{name}.csv").path.exists()  # finished: the journal is gone
        assert len(log_lines(tmp_path / f"{name}.log", "estimate")) == len(keys)
    assert "interleaved with b.csv" in " ".join(summaries[0].lines())


def test_a_file_done_earlier_resumes_and_only_its_missing_images_run(fakes, tiny_lmo, tmp_path, monkeypatch):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    keys = split.target_keys()
    a, b = Pipeline(counting(tmp_path / "a.log")), Pipeline(counting(tmp_path / "b.log"))
    run_split(ds, "test", a, tmp_path / "a.csv", keys=keys[:2], progress=False)
    seen = _spy(monkeypatch, {id(a): "a", id(b): "b"})
    sa, sb = run_splits(ds, "test", [(a, tmp_path / "a.csv"), (b, tmp_path / "b.csv")], keys=keys, progress=False)
    assert seen == [("b", keys[0]), ("b", keys[1]), ("a", keys[2]), ("b", keys[2])]
    assert (sa.n_resumed, sa.n_images, sb.n_resumed, sb.n_images) == (2, 1, 0, 3)
    assert got_rows(tmp_path / "a.csv") == got_rows(tmp_path / "b.csv") == expected_rows(split, keys)
    # everything done: nothing runs, both files stay
    seen.clear()
    again = run_splits(ds, "test", [(a, tmp_path / "a.csv"), (b, tmp_path / "b.csv")], keys=keys, progress=False)
    assert seen == [] and [s.n_resumed for s in again] == [3, 3]
    assert got_rows(tmp_path / "a.csv") == expected_rows(split, keys)
    # one file finished, the other gone: only its pipeline is set up and run, alone
    (tmp_path / "b.csv").unlink()
    setups = len(log_lines(tmp_path / "a.log", "setup"))
    sa, sb = run_splits(ds, "test", [(a, tmp_path / "a.csv"), (b, tmp_path / "b.csv")], keys=keys, progress=False)
    assert seen == [("b", k) for k in keys] and len(log_lines(tmp_path / "a.log", "setup")) == setups
    assert (sa.n_images, sb.n_images, sa.alongside, sb.alongside) == (0, 3, [], [])
    assert got_rows(tmp_path / "b.csv") == expected_rows(split, keys)


def test_two_runs_into_one_file_are_refused(fakes, tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    a = Pipeline(counting(tmp_path / "a.log"))
    with pytest.raises(PosekitError, match="each run needs its own file"):
        run_splits(ds, "test", [(a, tmp_path / "x.csv"), (a, tmp_path / "sub" / ".." / "x.csv")], progress=False)
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.slow
def test_two_processes_run_both_pipelines_and_give_the_local_files(fakes, tiny_lmo, tmp_path):
    """Workers hold both pipelines, set up on the driver and shipped: PPF's file equals a local run's."""
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    log = tmp_path / "calls.log"
    run_split(ds, "test", Pipeline(PPF), tmp_path / "local.csv", progress=False)
    sp, sc = run_splits(ds, "test", [(Pipeline(PPF), tmp_path / "ppf.csv"), (Pipeline(counting(log)),
                                                                             tmp_path / "counting.csv")],
                        progress=False, executor=ProcessExecutor(workers=2))
    assert same_rows(tmp_path / "local.csv", tmp_path / "ppf.csv") > 0
    assert got_rows(tmp_path / "counting.csv") == expected_rows(split, split.target_keys())
    assert sp.executor == sc.executor == "processes" and sp.n_images == sc.n_images == 3
    built, estimates = log_lines(log, "built"), log_lines(log, "estimate")
    assert len(built) == 1 and built[0][1] == str(os.getpid())  # built on the driver only, then shipped
    assert len(estimates) == 3 and all(e[3] != str(os.getpid()) for e in estimates)
