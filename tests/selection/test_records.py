"""The choice among scored combinations and the registry entry written."""
from __future__ import annotations

from dataclasses import replace

import pytest

from posekit.registry import Registry
from posekit.selection.candidates import ComboScore, DetectorCandidate
from posekit.selection.records import Selection, candidate_records, choose, write_selection


def _combo(det, verifier, ar, seconds, images=4):
    cand = DetectorCandidate("r", "lmo", det, "cutpaste", map50=0.5, box_map50=0.4, scored_on="val split")
    return ComboScore(cand, "ppf-masked", verifier, ar, ar, ar, ar, seconds, {"detector": 0.1, "pose": seconds - 0.1,
                                                                               "verifier": 0.0}, images)


def test_choose_best_ar_faster_on_ties_and_under_a_budget():
    a, b, c = _combo("x", "none", 0.6, 0.8), _combo("x", "featurepoint", 0.6, 1.2), _combo("y", "none", 0.7, 2.0)
    assert choose([a, b, c])[0] is c
    assert choose([a, b])[0] is a  # equal AR: the faster
    win, why = choose([a, b, c], max_time=1.0)
    assert win is a and why.startswith("best AR on 4 validation images among the 1 of 3 combinations under 1 s")
    win, why = choose([a, b, c], max_time=0.5)
    assert win is a and "no combination under 0.5 s per image" in why and "the fastest" in why
    assert choose([_combo("x", "none", 0.9, 0.1, images=0)]) == (None, "no combination could be scored on validation")


def test_min_gain_takes_the_fastest_within_it_of_the_best_ar():
    a, b, c = _combo("x", "none", 0.681, 0.64), _combo("x", "featurepoint", 0.682, 0.88), _combo("y", "none", 0.5, 0.3)
    assert choose([a, b, c])[0] is b  # without a margin the 0.001 better wins
    win, why = choose([a, b, c], min_gain=0.005)
    assert win is a and "the fastest within 0.005 of the best" in why and "AR 0.682 at 0.88 s" in why
    assert choose([a, b, c], min_gain=0.0009)[0] is b  # 0.001 is more than the margin
    assert choose([a, b, c], min_gain=0.2)[0] is c  # 0.5 is within 0.2 of 0.682
    win, why = choose([a, b, c], max_time=0.7, min_gain=0.005)
    assert win is a and "2 of 3 combinations under 0.7 s" in why


def test_a_pose_variant_must_beat_the_plain_combinations_by_more_than_min_gain():
    plain = _combo("x", "featurepoint", 0.675, 0.32)
    same = replace(_combo("x", "featurepoint", 0.675, 0.31), pose_params={"expand_labels": True})
    win, why = choose([plain, same], min_gain=0.005)
    assert win is plain and "the pose variant x/cutpaste + ppf-masked[expand_labels=true] + featurepoint " \
        "(AR 0.675 at 0.31 s) is not more than 0.005 better" in why  # the same AR, 0.01 s "faster": noise
    assert choose([plain, same])[0] is plain  # without a margin too: equal is not better
    better = replace(_combo("x", "none", 0.70, 0.45), pose_params={"expand_labels": True})
    win, why = choose([plain, better], min_gain=0.005)
    assert win is better and why.startswith("best AR")


def test_registry_entry_has_every_combination_and_the_pruned(tmp_path):
    reg_path = tmp_path / "registry.toml"
    reg_path.write_text("# kept\n")
    a, b = _combo("maskrcnn", "none", 0.6, 0.8), _combo("maskrcnn", "featurepoint", 0.65, 1.2)
    pruned = DetectorCandidate("r", "lmo", "retinamask", "cutpaste", map50=0.1, box_map50=0.1, scored_on="val split",
                               pruned="mask mAP@0.5 0.100 below the 1 best")
    skipped = DetectorCandidate("r", "lmo", "precomputed", skipped="no file")
    sel = Selection("lmo", "r", [a.candidate, pruned, skipped], [a, b], b, "best AR",
                    params={"detector": {"maskrcnn": {"score_threshold": 0.1}}, "pose": {}, "verifier": {}})
    recs = candidate_records(sel)
    assert [(r["detector"], r.get("verifier"), r.get("chosen")) for r in recs] == [
        ("maskrcnn", "none", False), ("maskrcnn", "featurepoint", True), ("retinamask", None, None),
        ("precomputed", None, None)]
    assert recs[0]["stage_seconds"] == {"detector": 0.1, "pose": 0.7, "verifier": 0.0}
    assert recs[2]["pruned"].startswith("mask mAP@0.5 0.100") and recs[3] == {"detector": "precomputed",
                                                                             "skipped": "no file"}
    registry = Registry.load(reg_path, check_plugins=False)
    assert write_selection(registry, sel, {"setting": "quick", "max_time": None})
    text = reg_path.read_text()
    assert text.startswith("# kept")
    entry = Registry.load(reg_path).entry("lmo")
    combo = entry.combination
    assert (combo.detector, combo.pose, combo.verifier, combo.trainset) == ("maskrcnn", "ppf-masked", "featurepoint",
                                                                          "cutpaste")
    assert combo.params == {"detector": {"score_threshold": 0.1}}
    assert entry.provenance["selected_by"] == "best AR" and "max_time" not in entry.provenance
    assert [c["time_per_image"] for c in entry.candidates[:2]] == pytest.approx([0.8, 1.2])
