"""Issue 15: no silent wrong results, honest exit codes, one-line errors; each case through the CLI.

Runs use the fast fake plugins of :mod:`tests._helpers` (``faulty`` detector,
``counting`` pose estimator) unless a case is about a real plugin's parameters;
those are checked before any work, so they never run PPF voting here.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from posekit.cli import cli, main
from posekit.datasets import BopDataset
from posekit.detections_io import mask_to_rle
from posekit.journal import ResultsJournal
from posekit.pipeline import Pipeline
from posekit.results import ResultRow, read_results, write_results

from tests._helpers import empty_registry, expected_rows, got_rows, install_fakes

FAKES = ["--detector", "faulty", "--pose", "counting"]


@pytest.fixture
def fakes(plugin_site, monkeypatch):
    install_fakes(plugin_site)
    monkeypatch.delenv("POSEKIT_REGISTRY", raising=False)
    return plugin_site


@pytest.fixture
def lmo_copy(tiny_lmo, tmp_path):
    root = tmp_path / "lmo-like"
    shutil.copytree(tiny_lmo, root)
    return root


def cli_run(argv, capsys) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``posekit ARGV`` through the real entry point."""
    try:
        main([str(a) for a in argv])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


def one_error_line(err: str) -> str:
    """The single ``error: ...`` line of stderr (no traceback, nothing after it)."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and lines[-1].startswith("error: "), err
    assert sum(line.startswith("error: ") for line in lines) == 1, err
    return lines[-1]


def run_fakes(root, tmp_path, *extra):
    return ["run", "--dataset", root, "--registry", empty_registry(tmp_path), *FAKES, "--quiet", *extra]


@pytest.fixture
def no_setup(monkeypatch):
    """Fail the test if any plugin's setup (the first real work of a run) is reached."""
    def boom(self, split):
        raise AssertionError("setup was reached: the error must come before any work")

    monkeypatch.setattr(Pipeline, "setup", boom)


# -- 1. resume mixes settings ----------------------------------------------------------------------
def test_resume_with_other_parameters_refuses_and_names_what_differs(fakes, tiny_lmo, tmp_path, capsys):
    out = tmp_path / "r.csv"
    assert cli_run(run_fakes(tiny_lmo, tmp_path, "--limit", "1", "--out", out), capsys)[0] == 0
    code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", out, "--param", "detector.bad_im=5"), capsys)
    line = one_error_line(err)
    assert code == 2 and f"{out}: was produced with other settings" in line
    assert "detector.bad_im: -1 -> 5" in line and "--fresh" in line and "another --out" in line
    assert len({r.key for r in read_results(out)}) == 1  # untouched
    code, stdout, _ = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", out, "--param", "detector.bad_im=5",
                                        "--fresh"), capsys)
    assert code == 0 and "3 images processed, 0 already done" in stdout
    record = json.loads(ResultsJournal(out).record_path.read_text())
    assert record["provenance"]["params"]["detector"]["bad_im"] == 5


def test_resume_with_another_dataset_or_split_refuses(fakes, tiny_lmo, lmo_copy, tmp_path, capsys):
    out = tmp_path / "r.csv"
    assert cli_run(run_fakes(tiny_lmo, tmp_path, "--limit", "1", "--out", out), capsys)[0] == 0
    code, _, err = cli_run(run_fakes(lmo_copy, tmp_path, "--out", out), capsys)
    assert code == 2 and f"dataset: \"{tiny_lmo.resolve()}\" -> \"{lmo_copy.resolve()}\"" in one_error_line(err)
    code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", out, "--split", "val"), capsys)
    assert code == 2 and 'split: "test" -> "val"' in one_error_line(err)


def test_the_journal_records_what_produced_it(fakes, tiny_lmo, tmp_path, capsys):
    from posekit import __version__
    from posekit.journal import HEADER_MARK

    out = tmp_path / "r.csv"
    assert cli_run(run_fakes(tiny_lmo, tmp_path, "--out", out, "--limit", "1"), capsys)[0] == 0
    record = json.loads(ResultsJournal(out).record_path.read_text())
    prov = record["provenance"]
    assert prov == {"posekit_version": __version__, "dataset": str(tiny_lmo.resolve()), "split": "test",
                    "detector": "faulty", "pose": "counting", "verifier": "none",
                    "params": {"detector": {"fault": "none", "bad_im": -1},
                               "pose": {"log": "", "crash_im": -1, "crash_times": 1, "hang_im": -1,
                                        "fail_import": False},
                               "verifier": {}}}
    assert record["images_done"] == 1 and record["last_run"]["images_processed"] == 1
    # While a run goes on, the journal's first line is the same provenance.
    journal = ResultsJournal(tmp_path / "j.csv")
    journal.start(prov)
    first = journal.path.read_text().splitlines()[0]
    assert first.startswith(HEADER_MARK + " ") and json.loads(first.split(" ", 1)[1]) == prov


def test_default_file_name_differs_when_parameters_differ(fakes, tiny_lmo, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli_run(run_fakes(tiny_lmo, tmp_path, "--limit", "1"), capsys)[0] == 0
    code, stdout, _ = cli_run(run_fakes(tiny_lmo, tmp_path, "--limit", "1", "--param", "detector.bad_im=0"), capsys)
    assert code == 0 and "1 image processed, 0 already done" in stdout  # not "0 processed, 1 already done"
    code, stdout, _ = cli_run(run_fakes(tiny_lmo, tmp_path, "--limit", "1", "--param", "detector.bad_im=+0"), capsys)
    assert code == 0 and "0 images processed, 1 already done" in stdout  # the same value: the same file
    names = sorted(p.name for p in (tmp_path / "results").glob("*.csv"))
    assert len(names) == 2 and "faulty+counting_lmo-like-test.csv" in names
    digest = next(n for n in names if n != "faulty+counting_lmo-like-test.csv")
    assert digest.startswith("faulty+counting-p") and digest.endswith("_lmo-like-test.csv") and "_" not in digest[:-18]


def test_a_second_run_to_the_same_out_refuses_while_the_first_holds_it(fakes, tiny_lmo, tmp_path, capsys):
    out = tmp_path / "r.csv"
    holder = subprocess.Popen(
        [sys.executable, "-c", ("import sys, time; from posekit.journal import RunLock; "
                                "RunLock(sys.argv[1], 'x').acquire(); print('held', flush=True); time.sleep(60)"),
         f"{out}.lock"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", out), capsys)
        line = one_error_line(err)
        assert code == 2 and f"{out}: another posekit run is writing it" in line
        assert f"held by process {holder.pid}" in line and not out.exists()
    finally:
        holder.kill()
        holder.wait()
    assert cli_run(run_fakes(tiny_lmo, tmp_path, "--out", out), capsys)[0] == 0  # free again
    assert not Path(f"{out}.lock").exists()


# -- 2. a missing registry is no silent oracle ---------------------------------------------------------
def test_a_named_registry_that_does_not_exist_is_an_error(tiny_lmo, tmp_path, capsys, monkeypatch, no_setup):
    missing = tmp_path / "missing.toml"
    code, _, err = cli_run(["run", "--dataset", tiny_lmo, "--limit", "1", "--registry", missing], capsys)
    assert code == 2 and f"error: {missing}: registry file not found" in one_error_line(err)
    monkeypatch.setenv("POSEKIT_REGISTRY", str(missing))
    code, _, err = cli_run(["run", "--dataset", tiny_lmo, "--limit", "1"], capsys)
    assert code == 2 and "registry file not found" in one_error_line(err)
    code, _, err = cli_run(["compare", "--dataset", tiny_lmo, "--limit", "1", "--out-dir", tmp_path / "c"], capsys)
    assert code == 2 and "registry file not found" in one_error_line(err) and not (tmp_path / "c").exists()


def test_no_registry_and_no_detector_is_an_error_never_the_oracle(tiny_lmo, tmp_path, capsys, monkeypatch,
                                                                   no_setup):
    monkeypatch.delenv("POSEKIT_REGISTRY", raising=False)
    monkeypatch.chdir(tmp_path)  # a folder other than the one with registry.toml
    code, _, err = cli_run(["run", "--dataset", tiny_lmo, "--limit", "1"], capsys)
    line = one_error_line(err)
    assert code == 2 and "no detector for dataset 'lmo-like': registry.toml does not exist" in line
    assert "posekit select" in line and "--detector oracle runs on the ground-truth masks" in line
    (tmp_path / "registry.toml").write_text('[datasets.other]\ndetector = "oracle"\npose = "ppf-masked"\n')
    code, _, err = cli_run(["run", "--dataset", tiny_lmo, "--limit", "1"], capsys)
    assert code == 2 and "has no [datasets.lmo-like] entry and no [defaults]" in one_error_line(err)
    code, _, err = cli_run(["compare", "--dataset", tiny_lmo, "--limit", "1"], capsys)
    assert code == 2 and "no hybrid for dataset 'lmo-like'" in one_error_line(err)


def test_run_says_which_combination_it_uses_and_why(fakes, tiny_lmo, tmp_path, capsys):
    reg = tmp_path / "registry.toml"
    reg.write_text('[defaults]\ndetector = "faulty"\npose = "counting"\n')
    base = ["run", "--dataset", tiny_lmo, "--registry", reg, "--quiet", "--limit", "1"]
    code, _, err = cli_run([*base, "--out", tmp_path / "a.csv"], capsys)
    assert code == 0
    assert (f"combination: faulty+counting (detector, pose, verifier from {reg} [defaults] "
            "(no [datasets.lmo-like] entry))") in err
    code, _, err = cli_run([*base, "--out", tmp_path / "b.csv", "--detector", "oracle"], capsys)
    assert code == 0 and ("combination: oracle+counting (detector from the command line; pose, verifier from "
                          f"{reg} [defaults] (no [datasets.lmo-like] entry); oracle gives the ground-truth masks)"
                          ) in err


# -- 3. typed parameters, checked before any work -----------------------------------------------------
def _captured_pipeline(monkeypatch):
    """Make the CLI's run_split a stub that records the pipeline it was given."""
    from posekit.runner import RunSummary

    seen = {}

    def fake_run_split(dataset, split, pipeline, out, **kwargs):
        seen["pipeline"] = pipeline
        return RunSummary(out=Path(out))

    monkeypatch.setattr("posekit.runner.run_split", fake_run_split)
    return seen


@pytest.mark.parametrize("value, icp", [("False", False), ("false", False), ("no", False), ("True", True),
                                        ("1", True)])
def test_param_pose_icp_false_turns_icp_off(tiny_lmo, tmp_path, capsys, monkeypatch, value, icp):
    seen = _captured_pipeline(monkeypatch)
    code, _, _ = cli_run(["run", "--dataset", tiny_lmo, "--registry", empty_registry(tmp_path), "--detector",
                          "oracle", "--pose", "ppf-masked", "--param", f"pose.icp={value}", "--out",
                          tmp_path / "r.csv"], capsys)
    assert code == 0 and seen["pipeline"].pose.params["icp"] is icp


@pytest.mark.parametrize("param, message", [
    ("pose.icp=maybe", "parameter icp='maybe' is not allowed: expected true or false"),
    ("pose.sample_step=abc", "parameter sample_step='abc' is not allowed: expected a number > 0"),
    ("pose.sample_step=-1", "parameter sample_step='-1' is not allowed: expected a number > 0"),
    ("detector.min_visib_fract=2", "parameter min_visib_fract='2' is not allowed: expected a number >= 0 and <= 1"),
    ("pose.no_such=1", "has no parameter 'no_such'"),
    ("icp=false", "--param 'icp=false': expected KIND.KEY=VALUE"),
])
def test_bad_param_values_are_one_line_errors_before_any_work(tiny_lmo, tmp_path, capsys, no_setup, param, message):
    out = tmp_path / "new" / "r.csv"
    code, _, err = cli_run(["run", "--dataset", tiny_lmo, "--registry", empty_registry(tmp_path), "--detector",
                            "oracle", "--pose", "ppf-masked", "--param", param, "--out", out], capsys)
    assert code == 2 and message in one_error_line(err)
    assert not (tmp_path / "new").exists()


def test_bad_param_in_compare_stops_before_any_work(tiny_lmo, tmp_path, capsys, no_setup):
    reg = tmp_path / "registry.toml"
    reg.write_text('[defaults]\ndetector = "oracle"\n')
    code, _, err = cli_run(["compare", "--dataset", tiny_lmo, "--registry", reg, "--out-dir", tmp_path / "c",
                            "--baseline-param", "pose.ref_stride=0"], capsys)
    assert code == 2 and "parameter ref_stride='0' is not allowed" in one_error_line(err)
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("variant, message", [
    ("expand_labels", "--pose-variant 'expand_labels': expected KEY=VALUE[,KEY=VALUE...]"),
    (",", "--pose-variant ',': expected KEY=VALUE"),
    ("no_such=1", "--pose-variant no_such=1: none of the pose candidates (ppf-masked) has all of no_such"),
    ("expand_labels=maybe", "parameter expand_labels='maybe' is not allowed: expected true or false"),
])
def test_a_bad_pose_variant_in_select_stops_before_any_training(tiny_lmo, tmp_path, capsys, monkeypatch, variant,
                                                                message):
    import posekit.selection.loop as loop

    def boom(*args, **kwargs):
        raise AssertionError("training was reached: the error must come before any work")

    monkeypatch.setattr(loop._Loop, "detectors", boom)
    reg = tmp_path / "registry.toml"
    code, _, err = cli_run(["select", "--dataset", tiny_lmo, "--registry", reg, "--quick", "--detectors", "maskrcnn",
                            "--pose-variant", variant, "--work-dir", tmp_path / "w", "--quiet"], capsys)
    assert code == 2 and message in one_error_line(err)
    assert not reg.exists()


# -- 4. --limit ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["run", "eval", "compare"])
@pytest.mark.parametrize("limit", ["-1", "0", "x"])
def test_limit_below_one_is_a_usage_error(tiny_lmo, tmp_path, capsys, no_setup, command, limit):
    argv = {"run": ["run", "--dataset", tiny_lmo, "--detector", "oracle"],
            "eval": ["eval", "--dataset", tiny_lmo, "--results", tmp_path / "r.csv"],
            "compare": ["compare", "--dataset", tiny_lmo]}[command]
    (tmp_path / "r.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    code, _, err = cli_run([*argv, "--limit", limit], capsys)
    line = one_error_line(err)
    assert code == 2 and "Invalid value for '--limit'" in line and f"see 'posekit {command} --help'" in line


def _required_options():
    import click

    ctx = click.Context(cli)
    for name in cli.list_commands(ctx):
        for param in cli.get_command(ctx, name).params:
            if isinstance(param, click.Option) and param.required:
                yield name, param


@pytest.mark.parametrize("command,option", [(c, p.opts[0]) for c, p in _required_options()])
def test_every_required_option_is_required(tiny_lmo, tmp_path, capsys, no_setup, command, option):
    """Left out, a required option is a usage error naming it, never a None passed on (click 8.3+ took
    an explicit ``default=None`` as a value: ``posekit detect`` without --out raised a TypeError)."""
    results = tmp_path / "r.csv"
    results.write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    detector = "maskrcnn" if command == "train-detector" else "oracle"
    given = {"--dataset": ["--dataset", tiny_lmo], "--detector": ["--detector", detector],
             "--out": ["--out", tmp_path / "x.json"], "--out-dir": ["--out-dir", tmp_path / "x"],
             "--results": ["--results", results]}
    params = [p for c, p in _required_options() if c == command]
    assert option in given, f"give a value for {command}'s required {option} here"
    argv = [a for p in params if p.opts[0] != option for a in given[p.opts[0]]]
    code, _, err = cli_run([command, *argv], capsys)
    assert code == 2 and f"Missing option '{option}'" in one_error_line(err)


def test_run_split_refuses_a_limit_below_one(tiny_lmo, tmp_path):
    from posekit.errors import PosekitError
    from posekit.registry import Combination
    from posekit.runner import run_split

    with pytest.raises(PosekitError, match="limit -1: give a number of images >= 1"):
        run_split(BopDataset(tiny_lmo), "test", Pipeline(Combination("oracle", "ppf-masked")), tmp_path / "r.csv",
                  limit=-1)


# -- 5. an image missing from scene_camera.json -------------------------------------------------------
def test_an_image_missing_from_scene_camera_is_a_skipped_image(fakes, lmo_copy, tmp_path, capsys):
    split = BopDataset(lmo_copy).split("test")
    keys = split.target_keys()
    gone = keys[1]
    path = lmo_copy / "test" / f"{gone[0]:06d}" / "scene_camera.json"
    doc = json.loads(path.read_text())
    del doc[str(gone[1])]
    path.write_text(json.dumps(doc))
    out = tmp_path / "r.csv"
    code, stdout, _ = cli_run(run_fakes(lmo_copy, tmp_path, "--out", out, "--limit", "2"), capsys)
    assert code == 3
    assert "1 image processed" in stdout and "1 image skipped:" in stdout and "1 x read: no camera entry" in stdout
    assert f"scene {gone[0]} image {gone[1]} (read): {path}: no camera entry" in stdout
    assert got_rows(out) == expected_rows(split, keys[:2], skip={gone})  # --limit 2 counted the missing image
    assert BopDataset(lmo_copy).split("test").target_keys() == keys


# -- 6. one bad precomputed detection drops that detection, not the image --------------------------------
def _detections_file(split, path, damage):
    entries = []
    for key in split.target_keys():
        for gt in split.gt(*key):
            mask = split.mask(*key, gt.gt_index)
            if mask.any():
                ys, xs = np.nonzero(mask)
                entries.append({"scene_id": key[0], "image_id": key[1], "category_id": gt.obj_id, "score": 0.9,
                                "bbox": [float(xs.min()), float(ys.min()), float(np.ptp(xs) + 1),
                                         float(np.ptp(ys) + 1)],
                                "segmentation": mask_to_rle(mask), "time": 0.1})
    damage(entries[0])
    path.write_text(json.dumps(entries))
    return entries


@pytest.mark.parametrize("damage, reason", [
    (lambda e: e.update(segmentation=mask_to_rle(np.ones((10, 12), bool))), "mask of wrong size"),
    (lambda e: e["segmentation"].update(counts="garbage!!"), "bad segmentation"),
    (lambda e: e["segmentation"].update(counts=[5, 7]), "bad segmentation"),
])
def test_a_bad_precomputed_detection_is_dropped_and_the_image_kept(fakes, tiny_lmo, tmp_path, capsys, damage,
                                                                    reason):
    split = BopDataset(tiny_lmo).split("test")
    dets = tmp_path / "dets.json"
    entries = _detections_file(split, dets, damage)
    first = (entries[0]["scene_id"], entries[0]["image_id"])
    out = tmp_path / "r.csv"
    code, stdout, _ = cli_run(["run", "--dataset", tiny_lmo, "--registry", empty_registry(tmp_path), "--detector",
                               "precomputed", "--param", f"detector.path={dets}", "--pose", "counting", "--out",
                               out, "--quiet"], capsys)
    assert code == 0, stdout
    assert "3 images processed" in stdout and "1 detection dropped:" in stdout
    assert f"1 x detector: {reason}" in stdout and f"{dets}: entry 0" in stdout
    rows = got_rows(out)
    assert {(r[0], r[1]) for r in rows} == set(split.target_keys())  # the damaged image still has its rows
    assert sum((r[0], r[1]) == first for r in rows) == sum((e["scene_id"], e["image_id"]) == first
                                                           for e in entries) - 1


# -- 7. eval questions what it is given ----------------------------------------------------------------
def _rows(split, keys, obj_id=None, scene_id=None, time_of=lambda k: 0.5):
    out = []
    for key in keys:
        for gt in split.gt(*key):
            out.append(ResultRow(scene_id if scene_id is not None else key[0], key[1],
                                 obj_id if obj_id is not None else gt.obj_id, 0.9, gt.pose.R, gt.pose.t,
                                 time_of(key)))
    return out


def _eval(root, csv, capsys, *extra):
    return cli_run(["eval", "--dataset", root, "--results", csv, "--quiet", *extra], capsys)


def test_eval_refuses_empty_results_and_unknown_objects_or_scenes(tiny_lmo, tmp_path, capsys):
    split = BopDataset(tiny_lmo).split("test")
    keys = split.target_keys()
    csv = tmp_path / "mine_lmo-like-test.csv"
    write_results(csv, [])
    code, _, err = _eval(tiny_lmo, csv, capsys)
    assert code == 2 and f"error: {csv}: no result rows: nothing to evaluate" in one_error_line(err)
    write_results(csv, _rows(split, keys) + _rows(split, keys[:1], obj_id=99))
    code, _, err = _eval(tiny_lmo, csv, capsys)
    assert code == 2 and "rows name objects the dataset does not have: obj_id 99" in one_error_line(err)
    write_results(csv, _rows(split, keys) + _rows(split, keys[:1], scene_id=42))
    code, _, err = _eval(tiny_lmo, csv, capsys)
    assert code == 2 and "rows name scenes the split does not have: scene_id 42" in one_error_line(err)


@pytest.mark.parametrize("scale, message", [
    (1e-3, r"median distance from the camera is 0\.\d+ mm, the ground truth's \d+ mm.*in metres.*multiply it by 1000"),
    (0.1, r"in centimetres.*multiply it by 10$"),
    (1e4, r"t is not in millimetres, or the results are of other images"),
])
def test_eval_refuses_translations_in_another_unit(tiny_lmo, tmp_path, capsys, scale, message):
    """The exact GT poses with t in metres scored AR 0 and no word of why."""
    import re
    from dataclasses import replace

    split = BopDataset(tiny_lmo).split("test")
    csv = tmp_path / "mine_lmo-like-test.csv"
    write_results(csv, [replace(r, t=r.t * scale) for r in _rows(split, split.target_keys())])
    code, _, err = _eval(tiny_lmo, csv, capsys)
    assert code == 2 and re.search(message, one_error_line(err))


def test_eval_keeps_poor_estimates_that_are_not_a_unit(tiny_lmo, tmp_path, capsys):
    from dataclasses import replace

    split = BopDataset(tiny_lmo).split("test")
    csv = tmp_path / "mine_lmo-like-test.csv"
    write_results(csv, [replace(r, t=r.t * 1.6) for r in _rows(split, split.target_keys())])
    code, stdout, _ = _eval(tiny_lmo, csv, capsys)
    ar = {line.split()[0]: line.split()[1] for line in stdout.splitlines() if line.startswith("AR")}
    assert code == 0 and ar["AR_MSSD"] == "0.0000" and float(ar["AR_MSPD"]) > 0.3  # same projections, 1.6x too far


def test_eval_warns_about_partial_coverage_and_limit_restricts_the_time(tiny_lmo, tmp_path, capsys):
    split = BopDataset(tiny_lmo).split("test")
    keys = split.target_keys()
    csv = tmp_path / "mine_lmo-like-test.csv"
    times = {k: float(i + 1) for i, k in enumerate(keys)}  # 1 s, 2 s, 3 s
    write_results(csv, _rows(split, keys[:1], time_of=times.get))
    code, stdout, err = _eval(tiny_lmo, csv, capsys)
    assert code == 0
    assert "warning: " in err and f"the results cover 1 of {len(keys)} target images" in err and "--limit N" in err
    assert "1 of 3 target images have results" in stdout
    write_results(csv, _rows(split, keys, time_of=times.get))
    code, stdout, err = _eval(tiny_lmo, csv, capsys, "--limit", "1")
    assert code == 0 and "warning" not in err
    lines = [line.split() for line in stdout.splitlines()]
    assert ["time", "/", "image", "1.000", "s"] in lines and ["AR", "1.0000"] in lines
    code, stdout, _ = _eval(tiny_lmo, csv, capsys)
    assert ["time", "/", "image", "2.000", "s"] in [line.split() for line in stdout.splitlines()]


def test_eval_uses_models_eval_models_info(lmo_copy, tmp_path, capsys):
    split = BopDataset(lmo_copy).split("test")
    keys = split.target_keys()
    rows = []
    for key in keys:  # every estimate 30 mm off along x
        for gt in split.gt(*key):
            rows.append(ResultRow(key[0], key[1], gt.obj_id, 0.9, gt.pose.R, gt.pose.t + [30.0, 0, 0], 0.5))
    csv = tmp_path / "mine_lmo-like-test.csv"
    write_results(csv, rows)
    json_out = tmp_path / "s.json"
    assert _eval(lmo_copy, csv, capsys, "--json", json_out)[0] == 0
    before = json.loads(json_out.read_text())["ar_mssd"]
    info_path = lmo_copy / "models_eval" / "models_info.json"
    info = json.loads(info_path.read_text())
    first = int(next(iter(info)))
    given = info[str(first)]["diameter"]
    for entry in info.values():
        entry["diameter"] *= 1.45  # every MSSD threshold 45 % larger (within the mesh check's 1.5x)
    info_path.write_text(json.dumps(info))
    assert BopDataset(lmo_copy).models_eval()[first].diameter == pytest.approx(1.45 * given)
    assert BopDataset(lmo_copy).models()[first].diameter == pytest.approx(info_path_diameter(lmo_copy, first))
    assert _eval(lmo_copy, csv, capsys, "--json", json_out)[0] == 0
    assert 0 < before < json.loads(json_out.read_text())["ar_mssd"]


def info_path_diameter(root, obj_id):
    return json.loads((root / "models" / "models_info.json").read_text())[str(obj_id)]["diameter"]


# -- 8. exit codes ----------------------------------------------------------------------------------
def test_a_run_with_skipped_images_exits_3_with_its_summary(fakes, lmo_copy, tmp_path, capsys):
    keys = BopDataset(lmo_copy).split("test").target_keys()
    bad = lmo_copy / "test" / f"{keys[0][0]:06d}" / "depth" / f"{keys[0][1]:06d}.png"
    bad.write_bytes(b"not a png")
    code, stdout, _ = cli_run(run_fakes(lmo_copy, tmp_path, "--out", tmp_path / "r.csv"), capsys)
    assert code == 3 and "2 images processed" in stdout and "1 image skipped:" in stdout and str(bad) in stdout


def test_every_image_failing_exits_3(fakes, lmo_copy, tmp_path, capsys):
    for png in (lmo_copy / "test").glob("*/depth/*.png"):
        png.write_bytes(b"")
    code, stdout, _ = cli_run(run_fakes(lmo_copy, tmp_path, "--out", tmp_path / "r.csv"), capsys)
    assert code == 3 and "0 images processed" in stdout and "3 images skipped:" in stdout


def test_a_clean_run_exits_0(fakes, tiny_lmo, tmp_path, capsys):
    code, stdout, _ = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", tmp_path / "r.csv"), capsys)
    assert code == 0 and "3 images processed, 0 already done" in stdout


# -- 9. one line, no traceback ------------------------------------------------------------------------
@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_run_into_a_read_only_folder_fails_before_any_work(fakes, tiny_lmo, tmp_path, capsys, no_setup):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", folder / "r.csv"), capsys)
    finally:
        folder.chmod(0o755)
    assert code == 2 and f"cannot write results file {folder / 'r.csv'}" in one_error_line(err)


def test_run_into_an_unwritable_folder_fails_before_any_work(fakes, tiny_lmo, tmp_path, capsys, no_setup):
    from posekit.cli._common import _probe_writable

    target = Path("/sys/posekit-test.csv")  # sysfs: not writable even by root
    if not Path("/sys").is_dir() or _probe_writable(Path("/sys")) is None:
        pytest.skip("no unwritable /sys here")
    code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", target), capsys)
    assert code == 2 and f"cannot write results file {target}: /sys" in one_error_line(err)


def test_a_read_only_filesystem_is_one_line(fakes, tiny_lmo, tmp_path, capsys, monkeypatch, no_setup):
    import tempfile

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", tmp_path / "r.csv"), capsys)
    assert code == 2 and "Read-only file system" in one_error_line(err)


def test_out_whose_parent_is_a_file(fakes, tiny_lmo, tmp_path, capsys, no_setup):
    (tmp_path / "afile").write_text("x")
    code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", tmp_path / "afile" / "r.csv"), capsys)
    assert code == 2 and f"{tmp_path / 'afile'} is a file, not a folder" in one_error_line(err)
    code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", tmp_path), capsys)
    assert code == 2 and f"'--out': File '{tmp_path}' is a directory" in one_error_line(err)


def test_eval_json_and_synth_out_dir_to_unwritable_paths(tiny_lmo, tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    split = BopDataset(tiny_lmo).split("test")
    csv = tmp_path / "mine_lmo-like-test.csv"
    write_results(csv, _rows(split, split.target_keys()))
    code, _, err = _eval(tiny_lmo, csv, capsys, "--json", tmp_path / "afile" / "s.json")
    assert code == 2 and "cannot write JSON file" in one_error_line(err)
    code, _, err = cli_run(["synth", "--profile", "lmo-like", "--quick", "--out-dir", tmp_path / "afile" / "ds"],
                           capsys)
    assert code == 2 and "cannot write dataset folder" in one_error_line(err)
    code, _, err = cli_run(["synth", "--profile", "lmo-like", "--quick", "--out-dir", "/sys/posekit-ds"], capsys)
    assert code == 2 and "cannot write dataset folder /sys/posekit-ds: /sys" in one_error_line(err)


def test_device_cuda_without_a_gpu(tiny_lmo, tmp_path, capsys, no_setup):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    code, _, err = cli_run(["run", "--dataset", tiny_lmo, "--detector", "oracle", "--device", "cuda"], capsys)
    assert code == 2 and one_error_line(err) == "error: no CUDA device; use --device cpu"
    code, _, err = cli_run(["run", "--dataset", tiny_lmo, "--detector", "oracle", "--device", "gpu"], capsys)
    assert code == 2 and "'gpu': expected cpu, cuda or cuda:N" in one_error_line(err)


def test_an_internal_error_is_one_line_with_code_1(tiny_lmo, tmp_path, capsys, monkeypatch):
    def bug(*args, **kwargs):
        raise TypeError("unsupported operand")

    monkeypatch.setattr("posekit.cli._common.choose_pipeline", bug)
    monkeypatch.setattr("posekit.cli.run.choose_pipeline", bug)
    code, _, err = cli_run(["run", "--dataset", tiny_lmo, "--detector", "oracle"], capsys)
    line = one_error_line(err)
    assert code == 1 and "internal error: TypeError: unsupported operand" in line and "POSEKIT_TRACEBACK=1" in line


# -- 10. Ctrl-C ---------------------------------------------------------------------------------------
def test_ctrl_c_says_what_was_saved_and_how_to_resume(plugin_site, tiny_lmo, tmp_path):
    install_fakes(plugin_site)
    keys = BopDataset(tiny_lmo).split("test").target_keys()
    out = tmp_path / "r.csv"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(plugin_site), os.environ.get("PYTHONPATH", "")]),
           "PYTHONUNBUFFERED": "1"}
    env.pop("POSEKIT_REGISTRY", None)
    argv = ["run", "--dataset", str(tiny_lmo), "--registry", empty_registry(tmp_path), *FAKES, "--quiet",
            "--param", f"pose.hang_im={keys[1][1]}", "--param", f"pose.log={tmp_path / 'log'}", "--out", str(out)]
    # A shell's background job starts with SIGINT ignored, and a child inherits that: give it Ctrl-C's default
    # (Python then turns SIGINT into KeyboardInterrupt), as an interactive terminal does.
    proc = subprocess.Popen([sys.executable, "-m", "posekit.cli", *argv], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    journal = ResultsJournal(out).path
    hanging = Path(f"{tmp_path / 'log'}.hang{keys[1][1]}")  # the fake writes it as it starts to hang
    deadline = time.time() + 120
    while time.time() < deadline and not (hanging.exists() and journal.exists() and "#done" in journal.read_text()):
        time.sleep(0.05)
    assert hanging.exists(), "the run did not reach its second image within 120 s"
    time.sleep(0.3)  # well inside the hang
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    line = stderr.strip().splitlines()[-1]
    assert line.startswith("interrupted: 1 image saved by this run (1 done in all, in ") and str(journal) in line
    assert "resume with: posekit run --dataset" in line and f"--out {out}" in line and "Traceback" not in stderr
    proc = subprocess.run([sys.executable, "-m", "posekit.cli", *argv], env=env, capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "2 images processed, 1 already done" in proc.stdout
    assert got_rows(out) == expected_rows(BopDataset(tiny_lmo).split("test"), keys)


# -- 12. the small things ----------------------------------------------------------------------------
def test_no_progress_bar_escapes_when_stderr_is_not_a_terminal(fakes, tiny_lmo, tmp_path):
    res = CliRunner().invoke(cli, ["run", "--dataset", str(tiny_lmo), "--registry", empty_registry(tmp_path),
                                   *FAKES, "--out", str(tmp_path / "r.csv")], catch_exceptions=False)
    assert res.exit_code == 0
    assert "\r" not in res.output and "\x1b[" not in res.output and "img/s" not in res.output


def test_results_files_follow_the_umask(fakes, tiny_lmo, tmp_path, capsys):
    old = os.umask(0o022)
    try:
        assert cli_run(run_fakes(tiny_lmo, tmp_path, "--out", tmp_path / "r.csv"), capsys)[0] == 0
    finally:
        os.umask(old)
    assert (tmp_path / "r.csv").stat().st_mode & 0o777 == 0o644
    assert ResultsJournal(tmp_path / "r.csv").record_path.stat().st_mode & 0o777 == 0o644


def test_a_failed_run_leaves_no_empty_output_folders(fakes, tiny_lmo, tmp_path, capsys, monkeypatch):
    from posekit.errors import PosekitError

    def fails(self, split):
        raise PosekitError("setup failed on purpose")

    monkeypatch.setattr(Pipeline, "setup", fails)
    code, _, err = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", tmp_path / "new" / "deeper" / "r.csv"), capsys)
    assert code == 2 and "setup failed on purpose" in one_error_line(err)
    assert not (tmp_path / "new").exists()


def test_a_detector_the_pose_stage_would_not_use_is_an_error(tiny_lmo, tmp_path, capsys, no_setup):
    base = ["run", "--dataset", tiny_lmo, "--registry", empty_registry(tmp_path), "--pose", "ppf-full"]
    code, _, err = cli_run([*base, "--detector", "oracle"], capsys)
    assert code == 2 and "--detector oracle is not used: pose plugin 'ppf-full' votes over the whole scene" in \
        one_error_line(err)
    code, _, err = cli_run([*base, "--param", "detector.min_visib_fract=0.5"], capsys)
    assert code == 2 and "detector.min_visib_fract given, but pose plugin 'ppf-full' uses no detector" in \
        one_error_line(err)


def test_the_summary_sums_the_time_of_each_stage(fakes, tiny_lmo, tmp_path, capsys):
    out = tmp_path / "r.csv"
    code, stdout, _ = cli_run(run_fakes(tiny_lmo, tmp_path, "--out", out), capsys)
    assert code == 0
    line = next(line for line in stdout.splitlines() if line.startswith("mean time per image"))
    assert all(f"{stage} " in line for stage in ("detector", "pose", "verifier")) and "reading the images" in line
    last = json.loads(ResultsJournal(out).record_path.read_text())["last_run"]
    stages = last["stage_seconds"]
    assert set(stages) == {"read", "detector", "pose", "verifier"} and all(v >= 0 for v in stages.values())
    # the image time (the rows' time) spans the detector, pose and verifier stages; reading is apart
    work = stages["detector"] + stages["pose"] + stages["verifier"]
    assert 0 < work <= last["seconds"] + 1e-9
    assert last["stage_seconds_per_image"]["read"] == pytest.approx(stages["read"] / 3)
    times = {r.key: r.time for r in read_results(out)}
    assert sum(times.values()) == pytest.approx(last["seconds"])
