"""Which detectors are candidates, and which candidate plugins get a --param."""
from __future__ import annotations

import pytest

from posekit.datasets import BopDataset
from posekit.errors import PluginError
from posekit.selection.candidates import DetectorCandidate, detector_candidates, route_params


def test_default_candidates_are_trainable_times_trainsets_then_the_selectable_others(tiny_lmo):
    messages = []
    cands = detector_candidates(BopDataset(tiny_lmo), str(tiny_lmo), None, ("cutpaste", "cutpaste+pbr"),
                                messages.append)
    assert [c.label for c in cands] == ["maskrcnn/cutpaste", "maskrcnn/cutpaste+pbr", "retinamask/cutpaste",
                                        "retinamask/cutpaste+pbr", "precomputed"]
    assert not any(c.skipped for c in cands) and not messages
    assert cands[0].trainable and not cands[-1].trainable


def test_cutpaste_pbr_needs_train_pbr(tmp_path):
    from tests.training.scenes import make_dataset

    root = make_dataset(tmp_path / "nopbr", n_objects=1, width=64, height=48, splits={"val": 1}, per_image=1)
    messages = []
    cands = detector_candidates(BopDataset(root), str(root), ["maskrcnn"], ("cutpaste", "cutpaste+pbr"),
                                messages.append)
    assert [(c.label, c.skipped) for c in cands] == [("maskrcnn/cutpaste", ""),
                                                     ("maskrcnn/cutpaste+pbr", "no train_pbr split")]
    assert messages == ["nopbr: no train_pbr split, skipping maskrcnn/cutpaste+pbr"]


def test_bad_names(tiny_lmo):
    ds = BopDataset(tiny_lmo)
    with pytest.raises(PluginError, match="reads the ground truth"):
        detector_candidates(ds, str(tiny_lmo), ["oracle"], ("cutpaste",), print)
    with pytest.raises(PluginError, match="no detector plugin named 'yolo'"):
        detector_candidates(ds, str(tiny_lmo), ["yolo"], ("cutpaste",), print)
    with pytest.raises(PluginError, match="unknown training set 'coco'"):
        detector_candidates(ds, str(tiny_lmo), ["maskrcnn"], ("coco",), print)


def test_params_go_to_the_plugins_that_declare_them():
    routed = route_params("detector", {"score_threshold": "0.1", "path": "d.json"},
                          ["maskrcnn", "retinamask", "precomputed"])
    assert routed == {"maskrcnn": {"score_threshold": "0.1"}, "retinamask": {"score_threshold": "0.1"},
                      "precomputed": {"path": "d.json"}}
    with pytest.raises(PluginError, match=r"--param pose.nope: none of the pose candidates \(ppf-masked\)"):
        route_params("pose", {"nope": "1"}, ["ppf-masked"])


def test_candidate_labels_and_run_params():
    c = DetectorCandidate("r", "d", "maskrcnn", "cutpaste", {"score_threshold": 0.1}, model="/m")
    assert c.label == "maskrcnn/cutpaste" and c.run_params() == {"score_threshold": 0.1, "model": "/m"}
    p = DetectorCandidate("r", "d", "precomputed", None, {"path": "x"})
    assert p.label == "precomputed" and p.run_params() == {"path": "x"}
