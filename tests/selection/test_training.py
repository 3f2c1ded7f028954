"""Selection's detector jobs: what counts as trained already, the longest-first cost, --retrain's clearing."""
from __future__ import annotations

import json

from posekit.selection.training import DetectorJob, clear_training, is_complete, job_cost, train_config
from posekit.training.store import write_meta


def _folder(tmp_path, config, complete=True):
    folder = tmp_path / "m"
    folder.mkdir(exist_ok=True)
    for name in ("weights.pt", "model.onnx", "checkpoint.pt", "race.json"):
        (folder / name).write_bytes(b"x")
    write_meta(folder, {"dataset": "d", "detector": config.detector, "trainset": config.trainset, "obj_ids": [1],
                        "input_size": [320, 240], "spec": {}, "config": config.to_dict(), "complete": complete})
    return folder


def test_complete_means_same_settings_trained_to_the_end(tmp_path):
    job = DetectorJob("r", "maskrcnn", "cutpaste", setting="quick")
    config = train_config(job)
    folder = _folder(tmp_path, config)
    assert is_complete(folder, config.digest())
    other = train_config(DetectorJob("r", "maskrcnn", "cutpaste", setting="quick", overrides={"epochs": 5}))
    assert not is_complete(folder, other.digest())
    assert not is_complete(_folder(tmp_path, config, complete=False), config.digest())
    (folder / "model.onnx").unlink()
    assert not is_complete(folder, config.digest())


def test_retrain_clears_model_checkpoint_and_race(tmp_path):
    job = DetectorJob("r", "maskrcnn", "cutpaste", setting="quick")
    folder = _folder(tmp_path, train_config(job))
    clear_training(folder)
    assert sorted(p.name for p in folder.iterdir()) == ["model.onnx", "weights.pt"]
    assert not is_complete(folder, train_config(job).digest())


def test_cost_is_epoch_cost_times_epochs():
    quick = {"setting": "quick", "overrides": {"epochs": 4}}
    mask = job_cost(DetectorJob("r", "maskrcnn", "cutpaste", **quick))
    assert mask == 4.0
    assert job_cost(DetectorJob("r", "retinamask", "cutpaste", **quick)) == 4 * 1.35
    assert job_cost(DetectorJob("r", "maskrcnn", "cutpaste", stop_after=1, **quick)) == 1.0
    assert job_cost(DetectorJob("r", "precomputed")) == 0.0


def test_a_complete_model_without_int8_heads_gets_them_without_training(tmp_path, monkeypatch):
    import posekit.selection.training as training
    import posekit.training as posekit_training
    from posekit.training.quantize import file_digest

    job = DetectorJob(str(tmp_path / "data"), "maskrcnn", "cutpaste", setting="quick", store=str(tmp_path / "store"))
    calls = []

    def fake_train(dataset, config, folder, **kw):
        calls.append(kw)
        meta = json.loads((folder / "meta.json").read_text())
        meta["int8"] = {"file": "model.int8.onnx", "source_sha256": file_digest(folder / "model.onnx"),
                        "weight_bits": 7}
        (folder / "model.int8.onnx").write_bytes(b"q")
        write_meta(folder, meta)

    class Dataset:
        name = "d"

    store = posekit_training.ModelStore(job.store)
    folder = store.entry_dir("d", "maskrcnn", "cutpaste")
    folder.parent.mkdir(parents=True)
    made = _folder(tmp_path, train_config(job))
    made.rename(folder)
    monkeypatch.setattr(posekit_training, "train_detector", fake_train)
    monkeypatch.setattr(training, "score_detector", lambda *a, **k: (0.5, 0.4))
    monkeypatch.setattr(training, "val_split", lambda dataset: "val")
    out = training._train_and_score(Dataset(), job, lambda *_: None)
    assert out["trained"] is False and out["map50"] == 0.5
    assert len(calls) == 1 and calls[0]["resume"] is True and "stop_after" not in calls[0]
    assert (folder / "model.int8.onnx").is_file()
    training._train_and_score(Dataset(), job, lambda *_: None)  # now it has them: nothing to do
    assert len(calls) == 1
