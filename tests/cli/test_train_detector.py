"""`posekit train-detector` and `posekit detect` end to end on the tiny dataset."""
from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from posekit.cli import cli, main
from posekit.datasets import BopDataset
from posekit.detections_io import read_detections


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def cli_model(tmp_path_factory):
    from tests.training.fixtures import keeping_int8, tiny_dataset

    root = tiny_dataset(tmp_path_factory.getbasetemp())
    work = tmp_path_factory.mktemp("cli")
    with keeping_int8():
        res = _train(root, work)
    # score_floor 0: after three steps the quick setting's 1024-unit box MLP calls every proposal background
    # (foreground probabilities about 0.002), under the network's default floor of 0.05, and `detect
    # --score-threshold 0` below is to write every detection the network gives.
    assert res.exit_code == 0, res.output
    return root, work, res.output


def _train(root, work):
    return run("train-detector", "--dataset", root, "--detector", "maskrcnn", "--quick", "--input-size", 128, 96,
               "--images", 12, "--epochs", 1, "--batch-size", 4, "--threads", 1, "--crops", "train_pbr",
               "--param", "train.score_floor=0", "--out-dir", work / "model", "--store", work / "store", "--quiet")


def test_train_detector_writes_folder_and_store(cli_model):
    root, work, output = cli_model
    assert "best validation mask mAP@0.5" in output and "model store:" in output
    meta = json.loads((work / "model" / "meta.json").read_text())
    assert meta["setting"] == "custom" and meta["config"]["images"] == 12 and meta["backbone"] == "efficientnet-lite0"
    assert (work / "store" / "tiny" / "maskrcnn" / "cutpaste" / "model.onnx").is_file()
    assert (work / "store" / "tiny" / "maskrcnn" / "cutpaste" / "model.int8.onnx").is_file()
    assert "int8 heads:" in output and meta["int8"]["calibration_images"] > 0


def test_detect_writes_bop_detections_and_scores(cli_model, tmp_path):
    root, work, _ = cli_model
    out = tmp_path / "dets.json"
    res = run("detect", "--dataset", root, "--split", "test", "--detector", "maskrcnn", "--model",
              work / "model", "--score-threshold", 0.0, "--out", out, "--limit", 2, "--quiet")
    assert res.exit_code == 0, res.output
    assert "mask mAP@0.5" in res.output and "box mAP@0.5" in res.output
    dets, times = read_detections(out)
    keys = BopDataset(root).split("test").target_keys()[:2]
    # BOP's format has entries only for images with detections.
    assert "in 2 images" in res.output and set(times) <= set(keys) and all(t > 0 for t in times.values())
    assert "s per image, int8 heads)" in res.output
    raw = json.loads(out.read_text())
    assert raw and {"scene_id", "image_id", "category_id", "score", "bbox", "segmentation", "time"} <= set(raw[0])
    assert {d.obj_id for v in dets.values() for d in v} <= {1, 2}
    assert all(d.mask.shape == (96, 128) for v in dets.values() for d in v)


def test_detect_uses_the_store_by_default(cli_model, tmp_path):
    root, work, _ = cli_model
    res = run("detect", "--dataset", root, "--detector", "maskrcnn", "--store", work / "store",
              "--runtime", "torch", "--out", tmp_path / "d.json", "--limit", 1, "--quiet")
    assert res.exit_code == 0, res.output
    assert "in 1 image (" in res.output and "float32)" in res.output  # the torch runtime runs float32


def test_detect_without_a_trained_model_is_a_clear_error(tiny_root, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("POSEKIT_STORE", str(tmp_path / "empty"))
    with pytest.raises(SystemExit) as info:
        main(["detect", "--dataset", str(tiny_root), "--detector", "maskrcnn", "--out", str(tmp_path / "d.json")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "posekit train-detector" in err and "Traceback" not in err


@pytest.mark.parametrize("args,message", [
    (["--detector", "oracle"], "detector 'oracle' (from 'posekit') cannot be trained; trainable detectors: maskrcnn"),
    (["--detector", "yolo"], "no detector plugin named 'yolo'"),
    (["--detector", "maskrcnn", "--param", "train.nope=1"], "training setting 'nope' does not exist"),
    (["--detector", "maskrcnn", "--param", "train.epochs=abc"], "training setting epochs='abc' is invalid: "
                                                                "expected an integer"),
    (["--detector", "maskrcnn", "--param", "train.epochs=0"], "training setting epochs=0 is invalid: at least 1"),
    (["--detector", "maskrcnn", "--param", "detector.runtime=torch"], "expected KIND.KEY=VALUE with KIND one of train"),
])
def test_train_detector_bad_input_is_one_line_and_exit_2(tiny_root, args, message, capsys):
    with pytest.raises(SystemExit) as info:
        main(["train-detector", "--dataset", str(tiny_root), *args])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_param_train_sets_any_setting():
    from posekit.training.config import TrainConfig, parse_train_params

    values = parse_train_params({"input_size": "128x96", "lr": "1e-3", "light_heads": "false", "crops": "'val'"})
    assert values == {"input_size": (128, 96), "lr": 0.001, "light_heads": False, "crops": "val"}
    assert TrainConfig.preset("quick", "maskrcnn", **values).setting == "custom"


def test_preview_draws_the_training_images_without_training(tiny_root, tmp_path):
    import cv2
    import numpy as np

    from posekit.training.config import TrainConfig
    from posekit.training.data import TrainingData
    from posekit.viz import palette

    args = ["--dataset", tiny_root, "--detector", "maskrcnn", "--quick", "--input-size", 128, 96, "--images", 40,
            "--crops", "train_pbr", "--out-dir", tmp_path / "model"]
    res = run("train-detector", *args, "--preview", tmp_path / "look.png")
    assert res.exit_code == 0, res.output
    assert res.output.strip() == str(tmp_path / "look.png") and not (tmp_path / "model").exists()
    pic = cv2.imread(str(tmp_path / "look.png"))[:, :, ::-1]
    assert pic.shape == (3 * 96 + 2 * 4, 4 * 128 + 3 * 4, 3)  # 12 tiles, 4 per row, 4-pixel gaps
    # Tile 0 is training image 0 as epoch 0 gives it (an independent draw of the same sample): the
    # outside of every instance is untouched, and its inner border takes its object's colour.
    ds = BopDataset(tiny_root)
    config = TrainConfig.preset("quick", "maskrcnn", input_size=(128, 96), images=40, crops="train_pbr")
    data = TrainingData(ds, config, ds.obj_ids)
    sample = data.training_sample(data.train_items[0], 0)
    tile0 = pic[:96, :128]
    colours = dict(zip(ds.obj_ids, palette(len(ds.obj_ids))))
    masks = sample.masks
    assert len(masks) and masks.any()
    below_caption = np.zeros((96, 128), bool)
    below_caption[24:] = True
    outside = ~masks.any(0) & below_caption
    for mask in masks:  # the obj_id labels, written above each mask's top-left corner
        ys, xs = np.nonzero(mask)
        if len(ys):
            outside[max(ys.min() - 16, 0): ys.min() + 2, max(xs.min() - 2, 0): xs.min() + 30] = False
    np.testing.assert_array_equal(tile0[outside], sample.image[outside])
    checked = 0
    for mask, obj in zip(masks, sample.obj_ids):
        border = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & below_caption
        if border.sum() > 10:
            assert (tile0[border] == colours[int(obj)]).all(-1).mean() > 0.9
            checked += 1
    assert checked >= 1


def test_preview_needs_a_png_name_before_any_work(tiny_root, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["train-detector", "--dataset", str(tiny_root), "--detector", "maskrcnn", "--quick",
              "--preview", str(tmp_path / "look.jpg")])
    assert info.value.code == 2
    assert "look.jpg: give a .png file name" in capsys.readouterr().err
