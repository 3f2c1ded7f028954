"""Int8 heads: written at export, kept or rewritten on a resume, carried by the store, refused when broken."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from posekit.errors import PluginError
from posekit.training.quantize import file_digest, int8_status, quantize_heads
from posekit.training.store import INT8_FILE, ModelStore, load_meta, write_meta
from tests.training.fixtures import tiny_config, tiny_dataset, trained_model
from tests.training.test_store import fake_model


def test_store_carries_the_int8_heads_and_drops_stale_ones(tmp_path):
    store = ModelStore(tmp_path / "store")
    src = fake_model(tmp_path / "a")
    (src / INT8_FILE).write_bytes(b"int8")
    entry = store.save(src)
    assert (entry.path / INT8_FILE).read_bytes() == b"int8"
    # A newer model of the same entry without int8 heads: the old ones are not its own.
    (src / INT8_FILE).unlink()
    entry = store.save(src)
    assert not (entry.path / INT8_FILE).exists()


def test_int8_status_names_what_is_wrong(tmp_path):
    folder = fake_model(tmp_path / "a")
    assert int8_status(folder, {}, "model.onnx") == (None, "the model was exported without int8 heads")
    meta = {"int8": {"file": INT8_FILE, "source_sha256": file_digest(folder / "model.onnx"),
                     "weight_bits": 7}}
    path, why = int8_status(folder, meta, "model.onnx")
    assert path is None and why.endswith("is missing")
    (folder / INT8_FILE).write_bytes(b"q")
    assert int8_status(folder, meta, "model.onnx") == (folder / INT8_FILE, "")
    (folder / "model.onnx").write_bytes(b"another")
    assert "another model.onnx" in int8_status(folder, meta, "model.onnx")[1]


def test_resume_rewrites_missing_int8_heads_and_keeps_good_ones(tmp_path):
    from posekit.training.train import train_detector

    base = tmp_path.parent  # the session's trained fixture, copied: it stays as it is
    out = tmp_path / "m"
    shutil.copytree(trained_model(base, "maskrcnn"), out)
    info = load_meta(out)["int8"]
    stamp = (out / INT8_FILE).stat().st_mtime_ns
    lines: list[str] = []
    train_detector(tiny_dataset(base), tiny_config("maskrcnn"), out, save_to_store=False, progress=False,
                   echo=lines.append)
    assert load_meta(out)["int8"] == info and (out / INT8_FILE).stat().st_mtime_ns == stamp
    assert not any(line.startswith("int8 heads:") for line in lines)
    (out / INT8_FILE).unlink()
    train_detector(tiny_dataset(base), tiny_config("maskrcnn"), out, save_to_store=False, progress=False,
                   echo=lines.append)
    again = load_meta(out)["int8"]
    assert (out / INT8_FILE).is_file() and again["source_sha256"] == info["source_sha256"]
    assert again["quantized_nodes"] == info["quantized_nodes"]
    assert any(line.startswith("int8 heads:") for line in lines)


def test_quantize_errors(tmp_path):
    folder = trained_model(tmp_path.parent, "maskrcnn")
    with pytest.raises(PluginError, match="no calibration images"):
        quantize_heads(folder / "model.onnx", tmp_path / "q.onnx", [])
    assert not (tmp_path / "q.onnx").exists()
    meta = load_meta(folder)
    w, h = meta["input_size"]
    x = np.random.default_rng(0).random((1, 3, h, w), dtype=np.float32)
    info = quantize_heads(folder / "model.onnx", tmp_path / "q.onnx", [x, x])
    assert info["calibration_images"] == 2 and (tmp_path / "q.onnx").is_file() and info["weight_bits"] == 7


def test_a_network_without_posekit_s_backbone_gets_no_int8_heads(tmp_path):
    import torch

    class Plain(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 4, 3)

        def forward(self, image):
            return self.conv(image)

    path = tmp_path / "plain.onnx"
    torch.onnx.export(Plain(), (torch.rand(1, 3, 16, 16),), str(path), dynamo=False, input_names=["image"])
    x = np.random.default_rng(0).random((1, 3, 16, 16), dtype=np.float32)
    with pytest.raises(PluginError, match="no backbone body"):
        quantize_heads(path, tmp_path / "q.onnx", [x])
    assert not (tmp_path / "q.onnx").exists()


def test_int8_heads_are_checked_against_float32_and_dropped_when_worse(tmp_path, monkeypatch):
    import posekit.training.train as train
    from posekit.training.quantize import int8_decided
    from posekit.training.runtime import DetectorRuntime

    base = tmp_path.parent
    kept = load_meta(trained_model(base, "maskrcnn"))["int8"]
    assert kept["checked_on"] > 0 and 0.0 <= kept["val_map50"] <= 1.0 and 0.0 <= kept["val_map50_fp32"] <= 1.0
    out = tmp_path / "m"
    shutil.copytree(trained_model(base, "maskrcnn"), out)
    (out / INT8_FILE).unlink()
    monkeypatch.setattr(train, "INT8_TOLERANCE", -1.0)  # any int8 model is "worse": dropped
    lines: list[str] = []
    train.train_detector(tiny_dataset(base), tiny_config("maskrcnn"), out, save_to_store=False, progress=False,
                         echo=lines.append)
    info = load_meta(out)["int8"]
    assert info["file"] is None and "validation mask mAP@0.5" in info["dropped"] and not (out / INT8_FILE).exists()
    assert any(line.startswith("int8 heads dropped") for line in lines)
    assert DetectorRuntime(out).precision == "fp32"
    with pytest.raises(PluginError, match="dropped at export"):
        DetectorRuntime(out, precision="int8")
    # Decided for this model.onnx: a resume does not try again.
    assert int8_decided(out, load_meta(out), "model.onnx")
    lines.clear()
    train.train_detector(tiny_dataset(base), tiny_config("maskrcnn"), out, save_to_store=False, progress=False,
                         echo=lines.append)
    assert not any(line.startswith("int8 heads") for line in lines)


def test_cpus_whose_8_bit_products_saturate():
    from posekit.training.quantize import _saturates

    avx2 = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma\n"
    assert _saturates("x86_64", avx2) and _saturates("AMD64", avx2.replace("avx2", "avx2 avx512f avx512bw"))
    assert not _saturates("x86_64", avx2.replace("fma", "fma avx512_vnni"))
    assert not _saturates("x86_64", avx2.replace("fma", "fma avx_vnni"))
    assert _saturates("x86_64", None) and _saturates("x86_64", "processor : 0\n")  # cannot tell: the worse case
    assert not _saturates("aarch64", None) and not _saturates("arm64", avx2)


def test_8_bit_heads_run_in_float32_where_they_saturate(tmp_path, monkeypatch):
    import posekit.training.quantize as quantize
    from posekit.training.quantize import int8_decided
    from posekit.training.runtime import DetectorRuntime

    out = tmp_path / "m"
    shutil.copytree(trained_model(tmp_path.parent, "maskrcnn"), out)
    meta = load_meta(out)
    assert meta["int8"]["weight_bits"] == 7
    old = {**meta, "int8": {k: v for k, v in meta["int8"].items() if k != "weight_bits"}}  # made before 7 bits
    write_meta(out, old)
    monkeypatch.setattr(quantize, "saturating_cpu", lambda: True)
    assert DetectorRuntime(out).precision == "fp32"
    path, why = int8_status(out, old, "model.onnx")
    assert path is None and "8-bit weights" in why and "without VNNI" in why
    assert not int8_decided(out, old, "model.onnx")  # a resume makes them again
    with pytest.raises(PluginError, match="8-bit weights"):
        DetectorRuntime(out, precision="int8")
    assert int8_decided(out, meta, "model.onnx") and int8_status(out, meta, "model.onnx")[0] == out / INT8_FILE
    monkeypatch.setattr(quantize, "saturating_cpu", lambda: False)  # a VNNI CPU runs the 8-bit ones
    assert DetectorRuntime(out).precision == "int8" and int8_decided(out, old, "model.onnx")
