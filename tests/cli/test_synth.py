"""``posekit synth`` and ``posekit show`` from the command line."""
from __future__ import annotations

import cv2
import pytest

from posekit.cli import main
from posekit.datasets import BopDataset

from tests.synth._helpers import TINY_SIZE


def run(argv):
    try:
        main(argv)
    except SystemExit as exc:
        return exc.code
    return 0


def test_synth_writes_a_dataset_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "tless-like"
    argv = ["synth", "--profile", "tless-like", "--out-dir", str(out), "--sizes", "train_pbr=0x1,val=0x1,test=1x1",
            "--width", "160", "--height", "120", "--seed", "4"]
    assert run(argv) == 0
    assert "test 1 images" in capsys.readouterr().out
    ds = BopDataset(out)
    assert ds.splits == ["test"] and ds.split("test").image_keys() == [(1, 0)]
    assert run(argv) == 2
    err = capsys.readouterr().err
    assert "already exist" in err and "--force" in err
    assert run([*argv, "--force"]) == 0


@pytest.mark.parametrize("argv, message", [
    (["synth", "--out-dir", "x"], "exactly one of --profile"),
    (["synth", "--profile", "tless-like", "--out-dir", "x", "--sizes", "test=abc"], "SPLIT=SCENESxIMAGES"),
    (["synth", "--profile", "tless-like", "--out-dir", "x", "--sizes", "bogus=1x1"], "unknown split 'bogus'"),
    (["synth", "--profile", "tless-like", "--out-dir", "x", "--distractors", "3-5"],
     "--distractors goes with --models"),
    (["synth", "--profile", "tless-like", "--out-dir", "x", "--distance", "600-900"], "--distance goes with --models"),
    (["synth", "--models", ".", "--out-dir", "x", "--distance", "0-900"], "the camera must be further than 0 mm"),
    (["synth", "--models", ".", "--out-dir", "x", "--distractors", "9-3"], "'9-3': give MIN-MAX with 0 <= MIN <= MAX"),
    (["synth", "--models", ".", "--out-dir", "x", "--distractors", "a-b"], "'a-b': give MIN-MAX"),
])
def test_synth_argument_errors(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run(argv) == 2
    assert message in capsys.readouterr().err


def test_show_writes_the_four_panel_picture(tiny_datasets, tmp_path, capsys):
    root = tiny_datasets("ycbv-like")
    png = tmp_path / "pic.png"
    assert run(["show", "--dataset", str(root), "--split", "test", "--scene", "1", "--image", "1", "--out", str(png)]) == 0
    assert capsys.readouterr().out.strip() == str(png)
    img = cv2.imread(str(png))
    w, h = TINY_SIZE
    assert img.shape == (2 * h + 4, 2 * w + 4, 3)
    # The top-left panel is the RGB image itself (below its label strip).
    rgb = cv2.imread(str(root / "test" / "000001" / "rgb" / "000001.png"))
    assert (img[30:h, 0:w] == rgb[30:h]).all()
    assert run(["show", "--dataset", str(root), "--split", "test", "--scene", "1", "--image", "7", "--out", str(png)]) == 2
    assert "has no image 7" in capsys.readouterr().err
