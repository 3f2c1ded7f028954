"""The example trainable package in examples/, through a real entry point only: trained, detected, selected."""
from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from posekit.cli import cli
from posekit.registry import Registry
from tests.conftest import write_dist

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "posekit-example-trainable"
NAME = "maskrcnn-mobilenet"
#: A training of seconds: 128 x 96 input, 12 images, one epoch.
TINY = ["input_size=128,96", "images=12", "epochs=1", "batch_size=4", "lr=0.005", "warmup_iters=2",
        "fpn_channels=32", "box_batch=32", "rpn_post_nms_train=100", "rpn_post_nms_test=100", "crops_per_object=4",
        "crops=train_pbr", "max_objects=4", "scene_backgrounds=3", "distractors=3", "score_floor=0.0"]


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def test_entry_point_matches_its_pyproject():
    text = (EXAMPLE / "pyproject.toml").read_text()
    assert '[project.entry-points.posekit]\nexample-trainable = "posekit_example_trainable.plugin"' in text


@pytest.fixture
def installed(plugin_site, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE / "src"))
    write_dist(plugin_site, "posekit-example-trainable", {"example-trainable": "posekit_example_trainable.plugin"})


def test_listed_as_trainable_without_importing_torch(installed):
    import subprocess
    import sys

    code = ("import sys; from posekit.manager import get_trainable; r = get_trainable('maskrcnn-mobilenet'); "
            "print(r.distribution, r.trainable.levels, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**__import__("os").environ, "PYTHONPATH": ":".join(sys.path)})
    assert out.stdout.split() == ["posekit-example-trainable", "(3,", "6)", "False"]


@pytest.mark.slow
def test_trained_detected_and_selected_through_its_entry_point(installed, tiny_root, tmp_path):
    store = tmp_path / "store"
    params = [a for p in TINY for a in ("--param", f"train.{p}")]
    res = run("train-detector", "--dataset", tiny_root, "--detector", NAME, "--quick", "--out-dir",
              tmp_path / "model", "--store", store, "--threads", 1, "--quiet", *params)
    assert res.exit_code == 0, res.output
    assert "best validation mask mAP@0.5" in res.output
    import json

    meta = json.loads((tmp_path / "model" / "meta.json").read_text())
    assert meta["detector"] == NAME and meta["backbone"] == "mobilenet_v3_large"
    assert meta["spec"]["levels"][0] >= 3  # the record's range starts at P3
    res = run("detect", "--dataset", tiny_root, "--split", "val", "--detector", NAME, "--model", tmp_path / "model",
              "--score-threshold", 0.0, "--out", tmp_path / "dets.json", "--quiet")
    assert res.exit_code == 0, res.output
    assert "mask mAP@0.5" in res.output
    # The selection trains in a worker process, which finds the plugin through the same entry point.
    reg = tmp_path / "registry.toml"
    res = run("select", "--dataset", tiny_root, "--detectors", f"{NAME},maskrcnn", "--trainsets", "cutpaste",
              "--verifiers", "none", "--quick", "--keep", 2, "--val-images", 1, "--registry", reg, "--store", store,
              "--executor", "processes", "--workers", 1, "--work-dir", tmp_path / "sel", "--quiet",
              "--param", "detector.score_threshold=0.0", *params)
    assert res.exit_code == 0, res.output
    entry = Registry.load(reg).entry("tiny")
    raced = {c["detector"] for c in entry.candidates if "ar" in c}
    assert raced == {NAME, "maskrcnn"}
    assert all(c["time_per_image"] > 0 and 0.0 <= c["ar"] <= 1.0 for c in entry.candidates if "ar" in c)
    best = max((c for c in entry.candidates if "ar" in c), key=lambda c: (c["ar"], -c["time_per_image"]))
    assert entry.combination.detector == best["detector"] and best["chosen"] is True
