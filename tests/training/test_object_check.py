"""A trained detector run on another dataset's objects is refused (plugins/detectors/learned.check_objects).

The ids alone did not tell: lmo-like's Mask R-CNN given to tless-like (objects 1-8 are ids of both) wrote
19 rows for one image with no word that they came from another dataset's detector.
"""
from __future__ import annotations

import json
import shutil

import pytest

from posekit.datasets import BopDataset
from posekit.errors import PluginError
from posekit.manager import get_plugin


def _dataset_with_diameter(tiny_root, tmp_path, obj_id: int, factor: float):
    root = tmp_path / "other"
    shutil.copytree(tiny_root, root, ignore=shutil.ignore_patterns("train_pbr", "val"))
    path = root / "models" / "models_info.json"
    info = json.loads(path.read_text())
    info[str(obj_id)]["diameter"] *= factor
    path.write_text(json.dumps(info))
    return BopDataset(root)


def test_meta_records_the_trained_objects_diameters(trained, tiny_root):
    _, folder = trained
    meta = json.loads((folder / "meta.json").read_text())
    info = BopDataset(tiny_root).models_info
    assert meta["diameters"] == {str(o): pytest.approx(info[o]["diameter"]) for o in (1, 2)}


def test_the_same_objects_pass_and_other_objects_are_refused(trained, tiny_root, tmp_path):
    detector, folder = trained
    plugin = get_plugin("detector", detector, model=str(folder))
    plugin.setup(BopDataset(tiny_root).split("test"))  # the dataset it was trained on
    same = _dataset_with_diameter(tiny_root, tmp_path / "a", 1, 1.0 + 1e-5)  # a copy, rounding aside
    get_plugin("detector", detector, model=str(folder)).setup(same.split("test"))
    other = _dataset_with_diameter(tiny_root, tmp_path / "b", 2, 1.2)
    with pytest.raises(PluginError) as err:
        get_plugin("detector", detector, model=str(folder)).setup(other.split("test"))
    message = str(err.value)
    d = BopDataset(tiny_root).models_info[2]["diameter"]
    assert f"trained on dataset 'tiny', whose object 2 has diameter {d:g} mm" in message
    assert f"object 2 of dataset 'other' ({other.root}) has {1.2 * d:g} mm" in message
    assert "posekit train-detector --dataset" in message


def test_an_older_meta_is_checked_against_its_training_dataset(trained, tiny_root, tmp_path):
    detector, folder = trained
    old = tmp_path / "old-model"
    shutil.copytree(folder, old)
    meta = json.loads((old / "meta.json").read_text())
    del meta["diameters"]  # written before the diameters were recorded
    (old / "meta.json").write_text(json.dumps(meta))
    other = _dataset_with_diameter(tiny_root, tmp_path, 1, 0.8)
    with pytest.raises(PluginError, match="has diameter .* this detector was trained on other objects"):
        get_plugin("detector", detector, model=str(old)).setup(other.split("test"))
    meta["dataset_root"] = str(tmp_path / "gone")  # nothing to compare with: the ids decide
    (old / "meta.json").write_text(json.dumps(meta))
    get_plugin("detector", detector, model=str(old)).setup(other.split("test"))
