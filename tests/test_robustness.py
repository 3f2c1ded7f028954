"""Bad input per image, malformed input files, and runs killed at any point.

The runs here use the two fast fake plugins of :mod:`tests._helpers`:
``faulty`` (a detector returning the split's GT visible masks, with one
fault injected on one image) and ``counting`` (a pose estimator that turns each
detection into a pose computed from the image and object ids, and logs its
calls), so that every expected row is known exactly.
"""
from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from posekit.cli import main as cli_main
from posekit.datasets import BopDataset
from posekit.errors import DatasetError, PosekitError, RegistryError, ResultsError
from posekit.journal import ResultsJournal, provenance
from posekit.pipeline import Pipeline
from posekit.registry import Combination, Registry
from posekit.results import read_results
from posekit.runner import run_split

from tests._helpers import empty_registry, expected_rows, fake_combo, got_rows

@pytest.fixture
def lmo_copy(tiny_lmo, tmp_path):
    root = tmp_path / "lmo-like"
    shutil.copytree(tiny_lmo, root)
    return root


def _image(root, key, folder="depth"):
    return root / "test" / f"{key[0]:06d}" / folder / f"{key[1]:06d}.png"


# -- bad input per image ----------------------------------------------------------
def _run_with_damage(lmo_copy, tmp_path, damage):
    ds = BopDataset(lmo_copy)
    split = ds.split("test")
    keys = split.target_keys()
    bad = keys[1]
    where = damage(bad)
    summary = run_split(ds, "test", Pipeline(fake_combo()), tmp_path / "out.csv", progress=False)
    assert got_rows(tmp_path / "out.csv") == expected_rows(split, keys, skip={bad})
    assert summary.n_images == len(keys) - 1 and len(summary.skipped) == 1
    skipped = summary.skipped[0]
    assert skipped.key == bad and skipped.stage == "read" and str(where) in skipped.error
    return summary


def test_corrupt_png_is_reported_by_file(fakes, lmo_copy, tmp_path):
    def damage(key):
        _image(lmo_copy, key, "rgb").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
        return _image(lmo_copy, key, "rgb")

    summary = _run_with_damage(lmo_copy, tmp_path, damage)
    assert summary.skipped[0].reason == "cannot decode image"
    assert "  1 x read: cannot decode image" in summary.lines()


def test_missing_png_is_reported_by_file(fakes, lmo_copy, tmp_path):
    def damage(key):
        _image(lmo_copy, key).unlink()
        return _image(lmo_copy, key).with_suffix("")

    summary = _run_with_damage(lmo_copy, tmp_path, damage)
    assert "  1 x read: image not found" in summary.lines()


def test_all_zero_depth_is_reported(fakes, lmo_copy, tmp_path):
    def damage(key):
        path = _image(lmo_copy, key)
        shape = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape
        cv2.imwrite(str(path), np.zeros(shape, np.uint16))
        return path

    summary = _run_with_damage(lmo_copy, tmp_path, damage)
    assert "all pixels zero or NaN" in summary.skipped[0].error
    assert "  1 x read: no valid depth" in summary.lines()


def test_nan_depth_is_reported(fakes, lmo_copy, tmp_path):
    def damage(key):  # a float depth image (TIFF) that is NaN everywhere
        path = _image(lmo_copy, key)
        shape = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape
        path.unlink()
        assert cv2.imwrite(str(path.with_suffix(".tif")), np.full(shape, np.nan, np.float32))
        return path.with_suffix(".tif")

    summary = _run_with_damage(lmo_copy, tmp_path, damage)
    assert summary.skipped[0].reason == "no valid depth"


def test_partly_nan_depth_counts_as_missing_pixels(lmo_copy):
    key = BopDataset(lmo_copy).split("test").target_keys()[0]
    path = _image(lmo_copy, key)
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth[:10] = np.nan
    path.unlink()
    cv2.imwrite(str(path.with_suffix(".tif")), depth)
    split = BopDataset(lmo_copy).split("test")
    frame, (_, scale) = split.frame(*key), split.camera(*key)
    assert (frame.depth[:10] == 0).all() and np.array_equal(frame.depth[10:], depth[10:] * np.float32(scale))
    assert (frame.depth[10:] > 0).mean() > 0.9


@pytest.mark.parametrize("fault, reason", [
    ("wrong_size", "mask of wrong size"),
    ("unknown_obj", "unknown obj_id"),
    ("empty_mask", "empty mask"),
])
def test_bad_detection_is_dropped_and_reported(fakes, tiny_lmo, tmp_path, fault, reason):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    keys = split.target_keys()
    bad = keys[2]
    out = tmp_path / "out.csv"
    summary = run_split(ds, "test", Pipeline(fake_combo(fault=fault, bad_im=bad[1])), out, progress=False)
    assert got_rows(out) == expected_rows(split, keys, drop=bad)  # the image's other detections still count
    assert summary.n_images == len(keys) and not summary.skipped
    assert [(d.key, d.stage, d.reason) for d in summary.dropped] == [(bad, "detector", reason)]
    assert "detection 0" in summary.dropped[0].error
    assert f"  1 x detector: {reason}" in summary.lines()


@pytest.mark.parametrize("fault, reason", [("raise", "RuntimeError"), ("not_a_list", "TypeError")])
def test_a_detector_that_raises_or_returns_garbage_skips_the_image(fakes, tiny_lmo, tmp_path, fault, reason):
    ds = BopDataset(tiny_lmo)
    split = ds.split("test")
    keys = split.target_keys()
    out = tmp_path / "out.csv"
    summary = run_split(ds, "test", Pipeline(fake_combo(fault=fault, bad_im=keys[0][1])), out, progress=False)
    assert got_rows(out) == expected_rows(split, keys, skip={keys[0]})
    assert [(s.key, s.stage, s.reason) for s in summary.skipped] == [(keys[0], "detector", reason)]
    assert f"  1 x detector: {reason}" in summary.lines()


def test_a_pose_plugin_returning_garbage_skips_the_image(fakes, tiny_lmo, tmp_path, monkeypatch):
    ds = BopDataset(tiny_lmo)
    keys = ds.split("test").target_keys()
    pipe = Pipeline(fake_combo())
    real = pipe.pose.estimate
    monkeypatch.setattr(pipe.pose, "estimate", lambda f, d, m: ["pose?"] if f.key == keys[1] else real(f, d, m))
    summary = run_split(ds, "test", pipe, tmp_path / "o.csv", progress=False)
    assert got_rows(tmp_path / "o.csv") == expected_rows(ds.split("test"), keys, skip={keys[1]})
    assert [(s.key, s.stage, s.reason) for s in summary.skipped] == [(keys[1], "pose", "TypeError")]
    assert "must return a list of PoseHypothesis, got str" in summary.skipped[0].error


def test_summary_counts_several_reasons(fakes, lmo_copy, tmp_path):
    ds = BopDataset(lmo_copy)
    keys = ds.split("test").target_keys()
    _image(lmo_copy, keys[0], "rgb").write_bytes(b"junk")
    _image(lmo_copy, keys[2]).unlink()
    summary = run_split(ds, "test", Pipeline(fake_combo(fault="raise", bad_im=keys[1][1])), tmp_path / "o.csv",
                        progress=False)
    assert summary.n_images == 0 and summary.skipped_by_reason() == {
        "read: cannot decode image": 1, "read: image not found": 1, "detector: RuntimeError": 1}
    assert "3 images skipped:" in summary.lines()


# -- malformed files: errors name the file and the line ------------------------------
def _cli_error(capsys, argv) -> str:
    with pytest.raises(SystemExit) as exc:
        cli_main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("error: ") and "Traceback" not in err
    return err.splitlines()[-1]


def _break_json(path):
    lines = path.read_text().splitlines()
    lines.insert(2, '  "oops": [1, 2,,')
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("relpath", ["test/000001/scene_camera.json", "models/models_info.json"])
def test_malformed_dataset_json_names_file_and_line(lmo_copy, tmp_path, capsys, relpath):
    path = lmo_copy / relpath
    _break_json(path)
    err = _cli_error(capsys, ["run", "--dataset", str(lmo_copy), "--registry", empty_registry(tmp_path),
                              "--detector", "oracle", "--out", str(tmp_path / "o.csv"), "--quiet"])
    assert f"{path}, line 3, column" in err and "malformed JSON" in err


def test_malformed_scene_gt_skips_its_images_naming_file_and_line(lmo_copy, tmp_path):
    path = lmo_copy / "test" / "000001" / "scene_gt.json"
    _break_json(path)  # the oracle reads it per image: each image of the scene is reported
    summary = run_split(BopDataset(lmo_copy), "test", Pipeline(Combination("oracle", "ppf-masked")),
                        tmp_path / "o.csv", progress=False)
    assert summary.n_images == 0 and len(summary.skipped) == 3
    assert all(s.stage == "detector" and f"{path}, line 3, column" in s.error for s in summary.skipped)


def test_malformed_registry_names_file_and_line(lmo_copy, tmp_path, capsys):
    reg = tmp_path / "registry.toml"
    reg.write_text('[defaults]\ndetector = "oracle"\npose = ppf-masked\n')
    err = _cli_error(capsys, ["run", "--dataset", str(lmo_copy), "--registry", str(reg), "--quiet"])
    assert f"{reg}, line 3" in err
    reg.write_text('[defaults]\ndetector = "oracle"\n\n[datasets.lmo-like]\ndetector = "oracle"\npose = 3\n')
    with pytest.raises(RegistryError, match=r"line 6: key 'datasets.lmo-like.pose'"):
        Registry.load(reg)


def test_malformed_results_csv_names_file_and_line(fakes, tiny_lmo, tmp_path, capsys):
    out = tmp_path / "o.csv"
    run_split(BopDataset(tiny_lmo), "test", Pipeline(fake_combo()), out, progress=False)
    lines = out.read_text().splitlines()
    lines[2] = lines[2].replace(",", ";", 2)
    out.write_text("\n".join(lines) + "\n")
    with pytest.raises(ResultsError, match=r"line 3: expected 7 comma-separated fields"):
        read_results(out)
    err = _cli_error(capsys, ["run", "--dataset", str(tiny_lmo), "--registry", empty_registry(tmp_path),
                              "--detector", "faulty", "--pose", "counting", "--out", str(out),
                              "--quiet"])  # resuming from a damaged results file
    assert f"{out}, line 3" in err


def test_malformed_detections_json_names_file_and_line(tiny_lmo, tmp_path, capsys):
    dets = tmp_path / "dets.json"
    dets.write_text('[\n {"scene_id": 1, "image_id": 0,\n  "category_id": 1 "score": 0.5}\n]\n')
    err = _cli_error(capsys, ["run", "--dataset", str(tiny_lmo), "--registry", empty_registry(tmp_path),
                              "--detector", "precomputed", "--param", f"detector.path=\"{dets}\"",
                              "--out", str(tmp_path / "o.csv"), "--quiet"])
    assert f"{dets}, line 3, column" in err


def test_wrong_values_in_scene_json_name_file_line_and_image(lmo_copy):
    split = BopDataset(lmo_copy).split("test")
    sid, im = split.target_keys()[1]
    path = lmo_copy / "test" / f"{sid:06d}" / "scene_camera.json"
    doc = json.loads(path.read_text())
    doc[str(im)]["depth_scale"] = "deep"
    path.write_text(json.dumps(doc, indent=2))
    line = next(n for n, text in enumerate(path.read_text().splitlines(), 1) if text.strip().startswith(f'"{im}":'))
    with pytest.raises(DatasetError, match=rf"scene_camera.json, line {line}: image {im}: could not convert"):
        BopDataset(lmo_copy).split("test").camera(sid, im)
    path = lmo_copy / "test" / f"{sid:06d}" / "scene_gt.json"
    doc = json.loads(path.read_text())
    doc[str(im)][0]["cam_t_m2c"] = [1, 2]
    path.write_text(json.dumps(doc, indent=2))
    with pytest.raises(DatasetError, match=rf"scene_gt.json, line \d+: image {im}, instance 0: ValueError"):
        BopDataset(lmo_copy).split("test").gt(sid, im)


def test_structurally_wrong_json_is_a_dataset_error(lmo_copy):
    (lmo_copy / "test" / "000001" / "scene_gt.json").write_text('[{"obj_id": 1}]\n')
    split = BopDataset(lmo_copy).split("test")
    with pytest.raises(DatasetError, match=r"scene_gt.json: must map image ids to entries"):
        split.gt(*split.target_keys()[0])


# -- no finished work lost ---------------------------------------------------------------
def _journal_of_full_run(fakes_site, tiny_lmo, tmp_path):
    """A complete journal (the run's blocks, as a kill before finishing leaves it) and the final file."""
    ds = BopDataset(tiny_lmo)
    ref = tmp_path / "ref.csv"
    run_split(ds, "test", Pipeline(fake_combo()), ref, progress=False)
    journal = ResultsJournal(tmp_path / "j.csv")
    journal.start(provenance(ds, "test", Pipeline(fake_combo())))
    rows = read_results(ref)
    for key in ds.split("test").target_keys():
        journal.append(key, [r for r in rows if r.key == key])
    return ds, ref, journal.path.read_bytes()


def test_a_run_killed_at_any_byte_resumes_to_the_same_file(fakes, tiny_lmo, tmp_path):
    ds, ref, full = _journal_of_full_run(fakes, tiny_lmo, tmp_path)
    cuts = sorted({0, len(full)} | {i + d for i, b in enumerate(full) if b == ord("\n") for d in (-1, 0, 1)}
                  | set(range(0, len(full), 37)))
    cuts = [c for c in cuts if 0 <= c <= len(full)]
    assert len(cuts) > 20
    for cut in cuts:
        out = tmp_path / f"cut{cut}.csv"
        ResultsJournal(out).path.write_bytes(full[:cut])  # what a SIGKILL after `cut` bytes leaves
        summary = run_split(ds, "test", Pipeline(fake_combo()), out, progress=False)
        assert got_rows(out) == got_rows(ref), f"killed after {cut} bytes"
        assert summary.n_resumed + summary.n_images == 3
        assert not ResultsJournal(out).path.exists()


def test_killed_between_final_rename_and_journal_removal(fakes, tiny_lmo, tmp_path):
    ds, ref, full = _journal_of_full_run(fakes, tiny_lmo, tmp_path)
    out = tmp_path / "o.csv"
    shutil.copy(ref, out)
    shutil.copy(ResultsJournal(ref).record_path, ResultsJournal(out).record_path)
    ResultsJournal(out).path.write_bytes(full)
    summary = run_split(ds, "test", Pipeline(fake_combo()), out, progress=False)
    assert summary.n_resumed == 3 and summary.n_images == 0 and got_rows(out) == got_rows(ref)


def test_damaged_done_mark_redoes_from_there(fakes, tiny_lmo, tmp_path):
    ds, ref, full = _journal_of_full_run(fakes, tiny_lmo, tmp_path)
    out = tmp_path / "o.csv"
    lines = full.decode().splitlines(keepends=True)
    marks = [i for i, line in enumerate(lines) if line.startswith("#done")]
    lines[marks[1]] = "#done x 1\n"
    ResultsJournal(out).path.write_text("".join(lines))
    summary = run_split(ds, "test", Pipeline(fake_combo()), out, progress=False)
    assert summary.n_resumed == 1 and summary.n_images == 2 and got_rows(out) == got_rows(ref)


def test_posekit_error_is_the_base_of_input_errors():
    assert all(issubclass(e, PosekitError) for e in (DatasetError, ResultsError, RegistryError))
