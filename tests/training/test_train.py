"""The training loop on a tiny dataset: outputs, metadata, store copy, resuming, data pipeline."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from posekit.datasets import BopDataset
from posekit.errors import TrainingError
from posekit.training.cutpaste import Sample
from posekit.training.data import TrainingData, augment, load_pbr_sample
from posekit.training.store import ModelStore

from .fixtures import tiny_config


def test_training_writes_a_complete_model_folder(trained, tmp_path_factory):
    detector, folder = trained
    meta = json.loads((folder / "meta.json").read_text())
    assert (folder / "weights.pt").is_file() and (folder / "model.onnx").is_file()
    assert meta["detector"] == detector and meta["dataset"] == "tiny" and meta["trainset"] == "cutpaste"
    assert meta["obj_ids"] == [1, 2] and meta["input_size"] == [128, 96] and meta["in_channels"] == 3
    assert meta["train_images"] == 14 and meta["val_images"] == 2
    hist = meta["history"]
    assert len(hist) == 1 and math.isfinite(hist[0]["loss"]) and hist[0]["loss"] > 0
    assert 0.0 <= meta["val_map50"] <= 1.0 and meta["val_map50"] == pytest.approx(hist[0]["val_map50"], abs=1e-5)
    assert meta["train_images_per_s"] > 0 and meta["posekit_version"]
    assert meta["spec"]["levels"] == meta["anchors"]["levels"]
    # The fixture trains with a store: the result was copied there.
    store = ModelStore(tmp_path_factory.getbasetemp() / "store")
    assert store.find("tiny", detector, "cutpaste").path == store.entry_dir("tiny", detector, "cutpaste")


def test_the_network_keeps_train_max_detections(trained):
    import warnings

    from posekit.training.runtime import DetectorRuntime

    _, folder = trained
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["config"]["max_detections"] == 30 and meta["spec"]["max_detections"] == 30
    rgb = BopDataset(meta["dataset_root"]).split("test").frame(1, 0).rgb
    rt = DetectorRuntime(folder, "onnx")
    boxes = rt.raw(rgb)[0]
    assert 0 < len(boxes) <= 30  # score floor 0: the graph stops at 30, not torchvision's 100
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rt.detect(rgb, score_threshold=0.0, max_detections=30)  # within the network's: no warning
    with pytest.warns(UserWarning, match=r"keeps at most 30 detections.*train.max_detections=50"):
        assert len(rt.detect(rgb, score_threshold=0.0, max_detections=50)) <= 30
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rt.detect(rgb, score_threshold=0.0, max_detections=50)  # once per runtime


def test_rerun_resumes_a_finished_run(trained, tiny_root, tmp_path):
    from posekit.training.train import train_detector

    detector, folder = trained
    before = json.loads((folder / "meta.json").read_text())
    lines = []
    result = train_detector(tiny_root, tiny_config(detector), folder, save_to_store=False, progress=False,
                            echo=lines.append)
    assert any("resuming" in line for line in lines)
    assert not any(line.startswith("epoch") for line in lines)  # nothing trained again
    assert result.meta["history"] == before["history"]


def test_changed_settings_start_afresh(tiny_root, tmp_path):
    from posekit.training.train import train_detector

    out = tmp_path / "m"
    train_detector(tiny_root, tiny_config("maskrcnn", images=10, max_objects=2), out, save_to_store=False,
                   progress=False, echo=lambda *_: None)
    lines = []
    train_detector(tiny_root, tiny_config("maskrcnn", images=10, max_objects=2, lr=0.005), out,
                   save_to_store=False, progress=False, echo=lines.append)
    assert any("other settings" in line for line in lines)
    assert sum(line.startswith("epoch") for line in lines) == 1


def test_stop_after_leaves_a_partial_model_that_a_later_run_trains_on(tiny_root, tmp_path):
    from posekit.training.train import train_detector

    out, cfg = tmp_path / "m", tiny_config("maskrcnn", images=10, max_objects=2, epochs=2, patience=5)
    first = train_detector(tiny_root, cfg, out, save_to_store=False, progress=False, echo=lambda *_: None,
                           stop_after=1)
    assert first.meta["complete"] is False and first.meta["epochs_run"] == 1 and len(first.meta["history"]) == 1
    assert (out / "model.onnx").is_file()  # usable as it is: the race scores it
    lines = []
    second = train_detector(tiny_root, cfg, out, save_to_store=False, progress=False, echo=lines.append)
    assert any("resuming" in line and "after epoch 1" in line for line in lines)
    assert [line.split(":")[0] for line in lines if line.startswith("epoch")] == ["epoch 2"]
    assert second.meta["complete"] is True and second.meta["epochs_run"] == 2
    assert second.meta["history"][0] == first.meta["history"][0]
    # A race asked again for 1 epoch cannot use a checkpoint 2 epochs on: it starts afresh.
    lines = []
    again = train_detector(tiny_root, cfg, out, save_to_store=False, progress=False, echo=lines.append, stop_after=1)
    assert any("more than the 1 asked for" in line for line in lines)
    assert again.meta["epochs_run"] == 1 and again.meta["complete"] is False


def test_training_data_split_is_fixed(tiny_root):
    ds = BopDataset(tiny_root)
    cfg = tiny_config("maskrcnn", images=20, trainset="cutpaste+pbr")
    a, b = TrainingData(ds, cfg, ds.obj_ids), TrainingData(ds, cfg, ds.obj_ids)
    assert a.val_items == b.val_items and a.train_items == b.train_items
    assert [i for i in a.val_items if i[0] == "cutpaste"] == [("cutpaste", 18), ("cutpaste", 19)]
    pbr_val = [i for i in a.val_items if i[0] == "pbr"]
    assert len(pbr_val) == 1 and pbr_val[0] not in a.train_items
    assert sum(i[0] == "pbr" for i in a.train_items) == 5
    s = a.sample(a.train_items[0])
    assert s.image.shape == (96, 128, 3)


def test_cutpaste_pbr_needs_train_pbr(tmp_path):
    from tests.training.scenes import make_dataset

    root = make_dataset(tmp_path / "nopbr", n_objects=1, width=64, height=48, splits={"val": 1}, per_image=1)
    ds = BopDataset(root)
    with pytest.raises(TrainingError, match="train_pbr"):
        TrainingData(ds, tiny_config("maskrcnn", trainset="cutpaste+pbr", crops="val"), ds.obj_ids)


def test_pbr_sample_matches_gt(tiny_root):
    split = BopDataset(tiny_root).split("train_pbr")
    s = load_pbr_sample(split, (1, 0), (128, 96))
    gts = split.gt(1, 0)
    assert list(s.obj_ids) == [g.obj_id for g in gts if split.mask(1, 0, g.gt_index).sum() >= 20]
    np.testing.assert_array_equal(s.masks[0], split.mask(1, 0, 0))
    np.testing.assert_array_equal(s.image, split.frame(1, 0).rgb)


def test_augment_flips_image_and_masks_together():
    ids = np.full((4, 6), -1, np.int16)
    ids[1, 0:2] = 0
    img = np.zeros((4, 6, 3), np.uint8)
    img[1, 0:2] = 255
    s = Sample(img, ids, np.array([3]))
    outs = [augment(s, np.random.default_rng(i), 1.0) for i in range(20)]
    flipped = [o for o in outs if (o.instance_map[1, 4:6] == 0).all()]
    coloured = [o for o in outs if (o.instance_map == ids).all()]
    assert flipped and coloured and len(flipped) + len(coloured) == 20
    for o in flipped:
        assert (o.image[1, 4:6] == 255).all() and (o.image[1, 0:4] == 0).all()
    assert all(augment(s, np.random.default_rng(i), 0.0) is s for i in range(5))


def test_to_tensors():
    from posekit.training.train import to_tensors

    ids = np.full((4, 6), -1, np.int16)
    ids[1:3, 2:5] = 0
    img = np.full((4, 6, 3), 51, np.uint8)
    x, target = to_tensors(Sample(img, ids, np.array([7])), {7: 1}, 1, "cpu")
    assert tuple(x.shape) == (1, 4, 6) and float(x.max()) == pytest.approx(0.2)
    assert target["labels"].tolist() == [1] and target["boxes"].tolist() == [[2, 1, 5, 3]]
    assert target["masks"].shape == (1, 4, 6) and int(target["masks"].sum()) == 6
    _, empty = to_tensors(Sample(img, np.full((4, 6), -1, np.int16), np.zeros(0, np.int64)), {7: 1}, 3, "cpu")
    assert tuple(empty["boxes"].shape) == (0, 4) and tuple(empty["masks"].shape) == (0, 4, 6)


def test_gray_dataset_trains_a_one_channel_network(tmp_path):
    from posekit.training.runtime import DetectorRuntime
    from posekit.training.train import train_detector
    from tests.training.scenes import make_dataset

    root = make_dataset(tmp_path / "gray", n_objects=1, width=64, height=48, splits={"train_pbr": 3, "test": 1},
                        per_image=2, distance_mm=300.0, gray=True)
    cfg = tiny_config("maskrcnn", input_size=(64, 48), images=10, max_objects=2)
    result = train_detector(root, cfg, tmp_path / "m", save_to_store=False, progress=False, echo=lambda *_: None)
    assert result.meta["in_channels"] == 1 and result.meta["spec"]["in_channels"] == 1
    frame = BopDataset(root).split("test").frame(1, 0)
    for runtime in ("onnx", "torch"):
        dets = DetectorRuntime(tmp_path / "m", runtime).detect(frame.rgb, score_threshold=0.0)
        assert all(d.mask.shape == (48, 64) and d.obj_id == 1 for d in dets)
    # threads 0: ONNX Runtime gets torch's thread count (a one-thread worker's), not a thread per core.
    import torch

    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        session = DetectorRuntime(tmp_path / "m", "onnx")._run.session
        assert session.get_session_options().intra_op_num_threads == 1
    finally:
        torch.set_num_threads(previous)


def test_crop_sources(tiny_root, tmp_path):
    from posekit.training.data import collect_crops
    from tests.training.scenes import make_dataset

    ds = BopDataset(tiny_root)
    for source in ("val", "train_pbr", "render"):
        crops = collect_crops(ds, [1, 2], source, 2, seed=0)
        assert {c.obj_id for c in crops} == {1, 2} and all(c.source_width == 128 for c in crops)
    assert len(collect_crops(ds, [1, 2], "render", 2, seed=0)) == 4
    # auto without train_pbr: renders only.
    root = make_dataset(tmp_path / "v", n_objects=1, width=64, height=48, splits={"val": 1}, per_image=1)
    assert len(collect_crops(BopDataset(root), [1], "auto", 2, seed=0)) == 2
    with pytest.raises(TrainingError, match="no train_pbr split"):
        collect_crops(BopDataset(root), [1], "train_pbr", 2, seed=0)


def test_crops_and_backgrounds_are_cached_per_dataset_and_settings(tiny_root, tmp_path, monkeypatch):
    import os
    import shutil

    import posekit.training.data as data_mod
    from posekit.training.data import cached_inputs

    root = shutil.copytree(tiny_root, tmp_path / "tiny")
    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path / "cache"))
    config = tiny_config("maskrcnn", crops="auto")
    dataset = BopDataset(root)
    built = []
    real = data_mod.collect_crops
    monkeypatch.setattr(data_mod, "collect_crops", lambda *a, **k: built.append(1) or real(*a, **k))
    crops, backgrounds = cached_inputs(dataset, config, [1, 2])
    assert built == [1] and len(list((tmp_path / "cache" / "training").glob("*.pkl"))) == 1
    again, again_bg = cached_inputs(BopDataset(root), config, [1, 2])
    assert built == [1]  # from the cache, equal to what was built
    assert [(c.obj_id, c.source_width) for c in again] == [(c.obj_id, c.source_width) for c in crops]
    assert all(np.array_equal(a.rgb, b.rgb) and np.array_equal(a.mask, b.mask) for a, b in zip(again, crops))
    assert len(again_bg.scenes) == len(backgrounds.scenes) > 0
    assert all(np.array_equal(a, b) for a, b in zip(again_bg.scenes, backgrounds.scenes))
    assert [d.rgb.shape for d in again_bg.distractors] == [d.rgb.shape for d in backgrounds.distractors]
    # Another setting, or a changed dataset file, makes them again.
    cached_inputs(dataset, tiny_config("maskrcnn", crops="auto", crops_per_object=3), [1, 2])
    assert built == [1, 1]
    info = root / "models" / "models_info.json"
    stat = info.stat()
    os.utime(info, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    cached_inputs(BopDataset(root), config, [1, 2])
    assert built == [1, 1, 1]
    # A truncated cache file is made again, not an error.
    for f in (tmp_path / "cache" / "training").glob("*.pkl"):
        f.write_bytes(b"\x80")
    cached_inputs(BopDataset(root), config, [1, 2])
    assert built == [1, 1, 1, 1]


@pytest.mark.parametrize("detector", ["maskrcnn", "retinamask"])
def test_bf16_steps_train_in_bfloat16_and_export_a_float32_network(detector, tiny_root, tmp_path):
    """precision bf16: the training steps' convolutions run in bfloat16 (autocast), the weights stay float32,
    the losses are finite, and the exported network is float32 and runs in ONNX Runtime."""
    import onnx
    import torch

    from posekit.training.runtime import DetectorRuntime
    from posekit.training.train import train_detector

    seen = []

    def record(module, args, output):
        if isinstance(module, torch.nn.Conv2d) and module.training:
            seen.append(output.dtype)

    hooks = torch.nn.modules.module.register_module_forward_hook(record)
    try:
        result = train_detector(tiny_root, tiny_config(detector, precision="bf16"), tmp_path / "m",
                                save_to_store=False, progress=False, echo=lambda *_: None)
    finally:
        hooks.remove()
    assert seen and set(seen) == {torch.bfloat16}  # every training-mode convolution ran in bfloat16
    meta = result.meta
    assert meta["precision"] == "bf16" and meta["config"]["precision"] == "bf16"
    assert math.isfinite(meta["history"][0]["loss"]) and meta["history"][0]["loss"] > 0
    state = torch.load(tmp_path / "m" / "weights.pt", map_location="cpu", weights_only=True)["state_dict"]
    assert {t.dtype for t in state.values() if torch.is_tensor(t) and t.is_floating_point()} == {torch.float32}
    graph = onnx.load(str(tmp_path / "m" / "model.onnx"))
    elem = {i.name: i.type.tensor_type.elem_type for i in graph.graph.input}
    assert elem["image"] == onnx.TensorProto.FLOAT
    rgb = BopDataset(tiny_root).split("test").frame(1, 0).rgb
    dets = DetectorRuntime(tmp_path / "m", "onnx").detect(rgb, score_threshold=0.0)
    assert all(d.mask.shape == rgb.shape[:2] for d in dets)


def test_objects_setting_trains_for_those_objects_and_leaves_the_others_to_the_background(tiny_root, tmp_path):
    """`--param train.objects=2`: LM-O's models/ holds 15 meshes and its test 8 of them. The network learns
    object 2 only; object 1's instances in the train_pbr images are background, its crops never pasted."""
    from posekit.training.train import train_detector

    ds = BopDataset(tiny_root)
    assert ds.obj_ids == [1, 2]
    split = ds.split("train_pbr")
    both, only = load_pbr_sample(split, (1, 0), (128, 96)), load_pbr_sample(split, (1, 0), (128, 96), obj_ids=[2])
    assert set(both.obj_ids) == {1, 2} and list(only.obj_ids) == [2]
    np.testing.assert_array_equal(only.masks[0], both.masks[list(both.obj_ids).index(2)])
    config = tiny_config("maskrcnn", trainset="cutpaste+pbr", objects="2")
    data = TrainingData(ds, config, config.object_ids(ds.obj_ids))
    assert {int(o) for it in data.train_items[:8] for o in data.sample(it).obj_ids} == {2}
    meta = train_detector(ds, config, tmp_path / "m", store=ModelStore(tmp_path / "store"), progress=False,
                          echo=lambda *_: None).meta
    assert meta["obj_ids"] == [2] and list(meta["diameters"]) == ["2"]
    with pytest.raises(TrainingError, match=r"objects \[7\] are not in the dataset's models_info.json"):
        tiny_config("maskrcnn", objects="2,7").object_ids(ds.obj_ids)
    with pytest.raises(TrainingError, match="comma-separated object ids"):
        tiny_config("maskrcnn", objects="two")
