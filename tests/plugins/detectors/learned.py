"""Checks shared by the maskrcnn and retinamask plugin tests."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from posekit import get_plugin
from posekit.datasets import BopDataset
from posekit.errors import PluginError
from posekit.testing import DetectorContract, box_scene_frame
from posekit.training.store import ModelStore, load_meta, write_meta
from tests.training.fixtures import tiny_dataset, trained_model


def _box_iou(a, b) -> float:
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    return ix * iy / (a[2] * a[3] + b[2] * b[3] - ix * iy)


class LearnedDetectorTests(DetectorContract):
    """The contract on a tiny trained model, plus loading from the store and the two runtimes."""

    detector_name = ""

    @pytest.fixture
    def root(self, tmp_path_factory):
        return tiny_dataset(tmp_path_factory.getbasetemp())

    @pytest.fixture
    def model_dir(self, tmp_path_factory):  # cached: trained once per session
        return trained_model(tmp_path_factory.getbasetemp(), self.detector_name)

    @pytest.fixture
    def detector(self, model_dir):
        # score_threshold 0: a one-epoch model is weak; the contract wants detections to check.
        return get_plugin("detector", self.detector_name, model=str(model_dir), score_threshold=0.0)

    @pytest.fixture
    def frames(self, root):
        split = BopDataset(root).split("test")
        return list(split.frames()) + [box_scene_frame()[0]]

    @pytest.fixture
    def object_ids(self):
        return {1, 2}

    def test_detects_something_to_check(self, detector, frames):
        assert sum(len(detector.detect(f)) for f in frames) > 0

    def test_sorted_by_score_and_capped(self, model_dir, frames):
        det = get_plugin("detector", self.detector_name, model=str(model_dir), score_threshold=0.0, max_detections=3)
        for frame in frames:
            scores = [d.score for d in det.detect(frame)]
            assert scores == sorted(scores, reverse=True) and len(scores) <= 3

    def test_setup_loads_store_entry(self, model_dir, root, tmp_path, monkeypatch):
        monkeypatch.setenv("POSEKIT_STORE", str(tmp_path / "store"))
        entry = ModelStore().save(model_dir)
        assert entry.path == tmp_path / "store" / "tiny" / self.detector_name / "cutpaste"
        det = get_plugin("detector", self.detector_name, score_threshold=0.0)
        split = BopDataset(root).split("test")
        det.setup(split)
        assert det.model_dir == entry.path
        frame = next(split.frames())
        direct = get_plugin("detector", self.detector_name, model=str(model_dir), score_threshold=0.0)
        assert [(d.obj_id, d.score) for d in det.detect(frame)] == [(d.obj_id, d.score) for d in direct.detect(frame)]

    def test_missing_store_entry_says_how_to_train(self, root, tmp_path, monkeypatch):
        monkeypatch.setenv("POSEKIT_STORE", str(tmp_path / "empty"))
        det = get_plugin("detector", self.detector_name)
        with pytest.raises(PluginError, match="posekit train-detector"):
            det.setup(BopDataset(root).split("test"))

    def test_detect_without_model_or_setup_is_an_error(self):
        with pytest.raises(PluginError, match="setup"):
            get_plugin("detector", self.detector_name).detect(box_scene_frame()[0])

    def test_folder_of_other_architecture_rejected(self, model_dir, tmp_path):
        other = tmp_path / "other"
        shutil.copytree(model_dir, other)
        meta = load_meta(other)
        meta["detector"] = "maskrcnn" if self.detector_name == "retinamask" else "retinamask"
        write_meta(other, meta)
        with pytest.raises(PluginError, match=f"not {self.detector_name}"):
            get_plugin("detector", self.detector_name, model=str(other)).detect(box_scene_frame()[0])

    def test_unknown_objects_rejected_at_setup(self, model_dir, root, tmp_path):
        other = tmp_path / "other"
        shutil.copytree(model_dir, other)
        meta = load_meta(other)
        meta["obj_ids"] = [1, 99]
        write_meta(other, meta)
        det = get_plugin("detector", self.detector_name, model=str(other))
        with pytest.raises(PluginError, match=r"\[99\]"):
            det.setup(BopDataset(root).split("test"))

    def test_torch_runtime_gives_the_same_detections(self, model_dir, frames):
        onnx = get_plugin("detector", self.detector_name, model=str(model_dir), score_threshold=0.0, precision="fp32")
        torch_ = get_plugin("detector", self.detector_name, model=str(model_dir), score_threshold=0.0,
                            runtime="torch")
        for frame in frames:
            a, b = onnx.detect(frame), torch_.detect(frame)
            # A barely trained network has many near-equal scores, so rounding may reorder them
            # (and swap the last of the 100 kept): match the best ten by label, score and box.
            assert abs(len(a) - len(b)) <= 2 and len(a) > 0
            for da in a[:10]:
                same = [db for db in b if db.obj_id == da.obj_id and abs(da.score - db.score) < 1e-3
                        and np.abs(np.subtract(da.bbox_xywh, db.bbox_xywh)).max() < 1.0]
                assert same, f"no torch detection matches {da.obj_id, da.score, da.bbox_xywh}"
                iou = max((da.mask & db.mask).sum() / (da.mask | db.mask).sum() for db in same)
                assert iou > 0.95

    def test_int8_heads(self, model_dir, frames, tmp_path):
        from posekit.training.quantize import BODY_PREFIX, file_digest
        from posekit.training.runtime import DetectorRuntime

        meta = load_meta(model_dir)
        info = meta["int8"]
        assert (model_dir / info["file"]).is_file() and info["source_sha256"] == file_digest(model_dir / "model.onnx")
        assert info["quantized_nodes"] > 0 and info["calibration_images"] > 0
        # The heads' weights are in 8 bits, the backbone body's are not.
        import onnx

        nodes = onnx.load(str(model_dir / info["file"])).graph.node
        quantized = {n.output[0] for n in nodes if n.op_type == "DequantizeLinear"}
        fed = [n for n in nodes if n.op_type in ("Conv", "Gemm") and n.input[1] in quantized]
        assert len(fed) == info["quantized_nodes"] and not any(n.name.startswith(BODY_PREFIX) for n in fed)
        assert DetectorRuntime(model_dir).precision == "int8"
        assert DetectorRuntime(model_dir, precision="fp32").precision == "fp32"
        assert DetectorRuntime(model_dir, "torch").precision == "fp32"
        with pytest.raises(PluginError, match="ONNX Runtime on the CPU"):
            DetectorRuntime(model_dir, "torch", precision="int8")
        # The same detections as float32, to within the heads' rounding.
        a8 = get_plugin("detector", self.detector_name, model=str(model_dir), score_threshold=0.0)
        a32 = get_plugin("detector", self.detector_name, model=str(model_dir), score_threshold=0.0, precision="fp32")
        matched = total = 0
        for frame in frames:
            d8, d32 = a8.detect(frame), a32.detect(frame)
            assert len(d8) > 0
            for da in d32[:5]:  # a one-epoch network: many near-equal scores, so look among the best 10
                total += 1
                matched += any(db.obj_id == da.obj_id and abs(db.score - da.score) < 0.1 * da.score + 0.002
                               and _box_iou(db.bbox_xywh, da.bbox_xywh) > 0.7 for db in d8[:10])
        assert matched >= 0.75 * total, (matched, total)
        # A frame the int8 session fails on is answered by the float32 one, with a warning (once).
        rt = DetectorRuntime(model_dir)
        good = rt.raw(frames[0].rgb)

        def fail(x):
            raise RuntimeError("Reshape failed")

        rt._run = fail
        with pytest.warns(UserWarning, match="int8 heads.*Reshape failed"):
            got = rt.detect(frames[0].rgb, score_threshold=0.0)
        want = a32.detect(frames[0])
        assert len(got) == len(want) and all(abs(g.score - w.score) < 1e-6 for g, w in zip(got, want))
        assert not np.array_equal(good[2], rt.raw(frames[0].rgb)[2])  # that was float32, not int8
        # A stale or missing int8 model: auto runs float32, int8 says why not.
        other = tmp_path / "stale"
        shutil.copytree(model_dir, other)
        meta["int8"]["source_sha256"] = "0" * 64
        write_meta(other, meta)
        assert DetectorRuntime(other).precision == "fp32"
        with pytest.raises(PluginError, match="another model.onnx"):
            DetectorRuntime(other, precision="int8")
        (other / info["file"]).unlink()
        with pytest.raises(PluginError, match="missing.*train-detector"):
            DetectorRuntime(other, precision="int8")

    def test_bad_parameters(self):
        with pytest.raises(PluginError, match="runtime"):
            get_plugin("detector", self.detector_name, runtime="tensorrt")
        with pytest.raises(PluginError, match="precision"):
            get_plugin("detector", self.detector_name, precision="int4")
        with pytest.raises(PluginError, match="score_threshold"):
            get_plugin("detector", self.detector_name, score_threshold=2.0)

    def test_class_and_record_share_one_declaration(self):
        from posekit.manager import get_record, load_factory

        record = get_record("detector", self.detector_name)
        assert load_factory(record).params_spec is record.params
