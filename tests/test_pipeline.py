"""Running combinations over a split: results, resume, faults."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from posekit.datasets import BopDataset
from posekit.journal import ResultsJournal, provenance
from posekit.pipeline import Pipeline
from posekit.registry import Combination
from posekit.results import read_results
from posekit.runner import run_split

from tests._helpers import counting, empty_registry, instances_seen

ORACLE = Combination("oracle", "ppf-masked", "none")


def rows_without_time(path):
    return [(r.scene_id, r.im_id, r.obj_id, round(r.score, 6), np.round(r.R, 6).tolist(), np.round(r.t, 4).tolist())
            for r in read_results(path)]


def test_run_writes_bop_results_with_one_time_per_image(tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    out = tmp_path / "oracle+ppf-masked_lmo-like-test.csv"
    summary = run_split(ds, "test", Pipeline(ORACLE), out, progress=False)
    rows = read_results(out)
    assert summary.n_images == 3 and summary.n_rows == len(rows) > 0 and not summary.skipped
    keys = ds.split("test").target_keys()
    assert [k for k in dict.fromkeys((r.scene_id, r.im_id) for r in rows)] == keys  # file order
    for key in keys:
        times = {r.time for r in rows if (r.scene_id, r.im_id) == key}
        assert len(times) == 1 and times.pop() > 0
    assert not (tmp_path / (out.name + ".partial")).exists()


def test_the_targets_instance_counts_reach_the_plugins(fakes, tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    log = tmp_path / "calls.log"
    run_split(ds, "test", Pipeline(counting(log)), tmp_path / "out.csv", progress=False)
    want: dict = {}
    for t in split.targets():
        want.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    assert instances_seen(log) == want and all(want.values())
    assert {k: split.instance_counts(*k) for k in want} == want
    assert split.instance_counts(*split.image_keys()[0]) == dict(split.frame(*split.image_keys()[0]).instances)


def test_rerun_skips_done_images_and_limit_extends(tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    whole = tmp_path / "whole.csv"
    run_split(ds, "test", Pipeline(ORACLE), whole, progress=False)
    part = tmp_path / "part.csv"
    first = run_split(ds, "test", Pipeline(ORACLE), part, limit=1, progress=False)
    assert first.n_images == 1
    second = run_split(ds, "test", Pipeline(ORACLE), part, progress=False)
    assert second.n_resumed == 1 and second.n_images == 2
    assert rows_without_time(part) == rows_without_time(whole)


def test_torn_journal_tail_is_redone(tiny_lmo, tmp_path):
    ds = BopDataset(tiny_lmo)
    out = tmp_path / "r.csv"
    journal = ResultsJournal(out)
    run_split(ds, "test", Pipeline(ORACLE), tmp_path / "ref.csv", progress=False)
    ref = read_results(tmp_path / "ref.csv")
    first_key = (ref[0].scene_id, ref[0].im_id)
    journal.start(provenance(ds, "test", Pipeline(ORACLE)))
    journal.append(first_key, [r for r in ref if (r.scene_id, r.im_id) == first_key])
    with open(journal.path, "a") as fh:
        fh.write("1,1,2,0.5,1 0 0 0 1 0 0 0 1,0 0")  # a killed write: no newline, no done mark
    rows, done = journal.recover()
    assert done == {first_key} and journal.path.read_text().endswith(f"#done {first_key[0]} {first_key[1]}\n")
    summary = run_split(ds, "test", Pipeline(ORACLE), out, progress=False)
    assert summary.n_resumed == 1 and summary.n_images == 2
    assert rows_without_time(out) == rows_without_time(tmp_path / "ref.csv")


def test_a_corrupt_image_is_reported_and_the_run_goes_on(tiny_lmo, tmp_path):
    import shutil

    root = tmp_path / "lmo-like"
    shutil.copytree(tiny_lmo, root)
    ds = BopDataset(root)
    sid, im = ds.split("test").target_keys()[1]
    (root / "test" / f"{sid:06d}" / "depth" / f"{im:06d}.png").write_bytes(b"\x89PNG broken")
    summary = run_split(ds, "test", Pipeline(ORACLE), tmp_path / "x.csv", progress=False)
    assert summary.n_images == 2 and len(summary.skipped) == 1
    skipped = summary.skipped[0]
    assert skipped.key == (sid, im) and skipped.stage == "read" and "cannot decode" in skipped.error
    assert any("1 x read" in line for line in summary.lines())


def test_a_plugin_that_raises_skips_the_image(tiny_lmo, tmp_path, monkeypatch):
    ds = BopDataset(tiny_lmo)
    pipe = Pipeline(ORACLE)
    calls = {"n": 0}
    real = pipe.pose.estimate

    def flaky(frame, dets, models):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("simulated plugin failure")
        return real(frame, dets, models)

    monkeypatch.setattr(pipe.pose, "estimate", flaky)
    summary = run_split(ds, "test", pipe, tmp_path / "y.csv", progress=False)
    assert summary.n_images == 2 and [s.stage for s in summary.skipped] == ["pose"]
    assert "simulated plugin failure" in summary.skipped[0].error


@pytest.mark.slow
def test_sigkill_then_resume_gives_the_uninterrupted_file(tiny_lmo, tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "posekit.cli", "run", "--dataset", str(tiny_lmo), "--detector", "oracle",
           "--pose", "ppf-masked", "--registry", empty_registry(tmp_path), "--quiet"]
    ref = tmp_path / "ref.csv"
    subprocess.run(cmd + ["--out", str(ref)], check=True, env=env, capture_output=True)
    out = tmp_path / "killed.csv"
    journal = Path(str(out) + ".partial")
    proc = subprocess.Popen(cmd + ["--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (journal.exists() and "#done" in journal.read_text()):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert journal.exists() and not out.exists()
    subprocess.run(cmd + ["--out", str(out)], check=True, env=env, capture_output=True)
    assert rows_without_time(out) == rows_without_time(ref)
