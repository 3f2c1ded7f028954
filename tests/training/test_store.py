"""The model store: layout, round trip, best-entry choice, errors."""
from __future__ import annotations

import pytest

from posekit.errors import PluginError
from posekit.training.store import MODEL_FILES, ModelStore, load_meta, store_root, write_meta


def fake_model(folder, dataset="lmo", detector="maskrcnn", trainset="cutpaste", val=0.5):
    write_meta(folder, {"dataset": dataset, "detector": detector, "trainset": trainset, "obj_ids": [1, 5],
                        "input_size": [64, 48], "spec": {}, "val_map50": val})
    (folder / "weights.pt").write_bytes(b"w" + trainset.encode())
    (folder / "model.onnx").write_bytes(b"o" + trainset.encode())
    return folder


def test_store_root(monkeypatch, tmp_path):
    monkeypatch.delenv("POSEKIT_STORE", raising=False)
    assert str(store_root()).endswith(".cache/posekit/models")
    monkeypatch.setenv("POSEKIT_STORE", str(tmp_path / "env"))
    assert store_root() == tmp_path / "env"
    assert store_root(tmp_path / "arg") == tmp_path / "arg"
    assert ModelStore().root == tmp_path / "env"


def test_save_find_list(tmp_path):
    store = ModelStore(tmp_path / "store")
    assert store.find("lmo", "maskrcnn") is None
    a = store.save(fake_model(tmp_path / "a", val=0.4))
    b = store.save(fake_model(tmp_path / "b", trainset="cutpaste+pbr", val=0.7))
    store.save(fake_model(tmp_path / "c", detector="retinamask", val=0.9))
    assert a.path == tmp_path / "store" / "lmo" / "maskrcnn" / "cutpaste"
    assert all((a.path / f).is_file() for f in MODEL_FILES)
    assert (b.path / "weights.pt").read_bytes() == b"wcutpaste+pbr"
    assert store.find("lmo", "maskrcnn").trainset == "cutpaste+pbr"  # best validation mAP
    assert store.find("lmo", "maskrcnn", "cutpaste").val_map == 0.4
    assert [(e.detector, e.trainset) for e in store.list("lmo")] == [
        ("maskrcnn", "cutpaste"), ("maskrcnn", "cutpaste+pbr"), ("retinamask", "cutpaste")]
    assert store.list("tless") == []
    # Saving again replaces the entry.
    store.save(fake_model(tmp_path / "a", val=0.95))
    assert store.find("lmo", "maskrcnn").trainset == "cutpaste"
    assert store.get("lmo", "maskrcnn", "cutpaste").onnx_path == a.path / "model.onnx"


def test_incomplete_entries_are_not_listed(tmp_path):
    store = ModelStore(tmp_path)
    entry = store.save(fake_model(tmp_path / "a"))
    (entry.path / "model.onnx").unlink()
    assert store.find("lmo", "maskrcnn") is None


def test_get_missing_names_the_fix(tmp_path):
    store = ModelStore(tmp_path)
    store.save(fake_model(tmp_path / "a", detector="retinamask"))
    with pytest.raises(PluginError, match=r"no trained maskrcnn .*'lmo'.*retinamask/cutpaste.*train-detector"):
        store.get("lmo", "maskrcnn")


def test_load_meta_errors(tmp_path):
    with pytest.raises(PluginError, match="no meta.json"):
        load_meta(tmp_path)
    (tmp_path / "meta.json").write_text("{broken")
    with pytest.raises(PluginError, match="cannot read"):
        load_meta(tmp_path)
    (tmp_path / "meta.json").write_text('{"dataset": "x"}')
    with pytest.raises(PluginError, match="missing detector"):
        load_meta(tmp_path)
    with pytest.raises(PluginError, match="bad dataset"):
        ModelStore(tmp_path).entry_dir("../x", "maskrcnn", "cutpaste")
