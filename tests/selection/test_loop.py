"""The candidate loop with training, mAP and combination scoring faked: what is trained, pruned, chosen, written."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from posekit.errors import PosekitError
from posekit.registry import Registry
from posekit.selection import select
from posekit.training.store import write_meta

REG = """# my notes survive
[defaults]
detector = "oracle"
pose = "ppf-masked"
"""
#: Final mask mAP@0.5 per (detector, trainset); a race's partial model scores 0.2 less.
MAP = {("maskrcnn", "cutpaste"): 0.61, ("maskrcnn", "cutpaste+pbr"): 0.72,
       ("retinamask", "cutpaste"): 0.55, ("retinamask", "cutpaste+pbr"): 0.69}
#: (AR, seconds per image) per (detector/trainset, verifier) with ppf-masked.
AR = {("maskrcnn/cutpaste+pbr", "none"): (0.60, 0.8), ("maskrcnn/cutpaste+pbr", "featurepoint"): (0.64, 1.4),
      ("retinamask/cutpaste+pbr", "none"): (0.62, 1.1), ("retinamask/cutpaste+pbr", "featurepoint"): (0.66, 1.7),
      ("maskrcnn/cutpaste", "none"): (0.50, 0.7), ("maskrcnn/cutpaste", "featurepoint"): (0.50, 0.9),
      ("retinamask/cutpaste", "none"): (0.45, 0.9), ("retinamask/cutpaste", "featurepoint"): (0.45, 1.0),
      ("precomputed", "none"): (0.9, 0.3), ("precomputed", "featurepoint"): (0.9, 0.4)}

#: A pose variant's (AR, seconds) change to the plain pose plugin's, by its sorted parameters.
VARIANT_AR = {(("expand_labels", True),): (0.05, 0.2), (("expand_labels", True), ("expand_score", 0.7)): (-0.1, 0.2)}


@pytest.fixture
def fakes(monkeypatch, tmp_path):
    """Training writes a store entry at once (honouring stop_after); scoring returns the tables above."""
    import posekit.selection.loop as loop
    import posekit.selection.training as jobs
    import posekit.training as training
    from posekit.training.quantize import file_digest

    calls = {"train": [], "combos": [], "race_map": {}}

    def train(dataset, config, out=None, store=None, save_to_store=True, progress=True, echo=print, stop_after=None,
              resume=True):
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        for name in ("weights.pt", "model.onnx", "model.int8.onnx"):  # int8 heads too, as training writes them
            (folder / name).write_bytes(b"x")
        write_meta(folder, {"dataset": dataset.name, "detector": config.detector, "trainset": config.trainset,
                            "obj_ids": dataset.obj_ids, "input_size": [320, 240], "spec": {}, "setting": config.setting,
                            "val_map50": 0.5, "complete": stop_after is None, "config": config.to_dict(),
                            "epochs_run": stop_after or config.epochs,
                            "int8": {"file": "model.int8.onnx", "source_sha256": file_digest(folder / "model.onnx"),
                                     "weight_bits": 7}})
        calls["train"].append((config.detector, config.trainset, stop_after))

    real_score = jobs.score_detector

    def score(dataset, split, detector, params, limit=None):
        if "model" not in params:  # a non-trainable detector: really scored
            return real_score(dataset, split, detector, params, limit)
        meta = json.loads((Path(params["model"]) / "meta.json").read_text())
        value = MAP[(detector, meta["trainset"])] - (0.0 if meta["complete"] else 0.2)
        value = calls["race_map"].get((detector, meta["trainset"], meta["epochs_run"]), value)
        return value, value - 0.01

    def combos(state, job):
        calls["combos"].append(job.label)
        calls.setdefault("variants", []).append(job.pose_variants)
        specs = [(p, {}) for p in job.poses] + [(p, dict(v)) for p, v in job.pose_variants]

        def scores(variant, v):  # a variant: VARIANT_AR's change to the plain AR and time
            ar, seconds = AR[(job.label, v)]
            dar, dt = VARIANT_AR.get(tuple(sorted(variant.items())), (0.0, 0.0)) if variant else (0.0, 0.0)
            return ar + dar, seconds + dt

        return [{"pose": p, "pose_params": variant, "verifier": v, "ar": scores(variant, v)[0], "ar_vsd": 0.0,
                 "ar_mssd": 0.0, "ar_mspd": 0.0, "time_per_image": scores(variant, v)[1],
                 "stage_seconds": {"detector": 0.1, "pose": 0.5, "verifier": AR[(job.label, v)][1] - 0.6},
                 "images": 4, "skipped": 0, "results": f"{job.label}-{v}.csv"}
                for p, variant in specs for v in job.verifiers]

    monkeypatch.setattr(training, "train_detector", train)
    monkeypatch.setattr(jobs, "score_detector", score)
    monkeypatch.setattr(loop, "score_combinations", combos)
    reg = tmp_path / "registry.toml"
    reg.write_text(REG)
    return calls, reg, tmp_path / "store"


def run(root, reg, store, **kwargs):
    kwargs = {"detectors": ["maskrcnn", "retinamask"], "setting": "quick", "echo": lambda m: None, **kwargs}
    return select([root], reg, store=store, quiet=True, **kwargs)[0]


def test_every_combination_scored_and_the_best_ar_written(tiny_lmo, fakes):
    calls, reg, store = fakes
    sel = run(tiny_lmo, reg, store)
    assert sorted(calls["train"]) == sorted((d, t, None) for d, t in MAP)
    # Pruned to the 2 best by mAP: maskrcnn/cutpaste+pbr (0.72) and retinamask/cutpaste+pbr (0.69).
    assert sorted(calls["combos"]) == ["maskrcnn/cutpaste+pbr", "retinamask/cutpaste+pbr"]
    assert sel.winner.label == "retinamask/cutpaste+pbr + ppf-masked + featurepoint" and sel.written
    text = reg.read_text()
    assert "# my notes survive" in text
    entry = Registry.load(reg, check_plugins=False).entry("lmo-like")
    combo = entry.combination
    assert (combo.detector, combo.trainset, combo.pose, combo.verifier) == ("retinamask", "cutpaste+pbr",
                                                                          "ppf-masked", "featurepoint")
    scored = {(c["detector"], c["trainset"], c["verifier"]): (c["ar"], c["time_per_image"])
              for c in entry.candidates if "ar" in c}
    assert scored == {("maskrcnn", "cutpaste+pbr", "none"): (0.60, 0.8),
                      ("maskrcnn", "cutpaste+pbr", "featurepoint"): (0.64, 1.4),
                      ("retinamask", "cutpaste+pbr", "none"): (0.62, 1.1),
                      ("retinamask", "cutpaste+pbr", "featurepoint"): (0.66, 1.7)}
    pruned = {(c["detector"], c["trainset"]): c["pruned"] for c in entry.candidates if "pruned" in c}
    assert set(pruned) == {("maskrcnn", "cutpaste"), ("retinamask", "cutpaste")}
    assert "below the 2 best" in pruned["maskrcnn", "cutpaste"]
    assert sum(c.get("chosen", False) for c in entry.candidates) == 1
    assert entry.provenance["selected_by"].startswith("best AR on 4 validation images")
    assert entry.provenance["keep"] == 2 and entry.provenance["setting"] == "quick"


def test_max_time_picks_the_best_ar_under_the_budget(tiny_lmo, fakes):
    calls, reg, store = fakes
    sel = run(tiny_lmo, reg, store, max_time=1.2)
    # Under 1.2 s: maskrcnn+none (0.60, 0.8 s) and retinamask+none (0.62, 1.1 s).
    assert sel.winner.label == "retinamask/cutpaste+pbr + ppf-masked + none"
    assert "2 of 4 combinations under 1.2 s" in sel.reason
    sel = run(tiny_lmo, reg, store, max_time=0.5)
    assert sel.winner.label == "maskrcnn/cutpaste+pbr + ppf-masked + none" and "the fastest" in sel.reason
    entry = Registry.load(reg, check_plugins=False).entry("lmo-like")
    assert entry.provenance["max_time"] == 0.5


def test_a_second_selection_reuses_the_store(tiny_lmo, fakes):
    calls, reg, store = fakes
    run(tiny_lmo, reg, store)
    again = run(tiny_lmo, reg, store, keep=1)
    assert len(calls["train"]) == 4 and not any(c.trained for c in again.detectors)
    assert calls["combos"][2:] == ["maskrcnn/cutpaste+pbr"]  # keep=1: only the best detector's combinations
    assert again.winner.label == "maskrcnn/cutpaste+pbr + ppf-masked + featurepoint"
    run(tiny_lmo, reg, store, keep=1, retrain=True)
    assert len(calls["train"]) == 8


def test_a_race_trains_everyone_briefly_and_only_the_survivors_to_the_end(tiny_lmo, fakes):
    calls, reg, store = fakes
    # Apart enough to call after one epoch (no second leg): 0.52 against 0.35 at most.
    calls["race_map"].update({("retinamask", "cutpaste+pbr", 1): 0.35, ("maskrcnn", "cutpaste", 1): 0.30,
                              ("retinamask", "cutpaste", 1): 0.25})
    race = {**{k: v - 0.2 for k, v in MAP.items()}, **{k[:2]: v for k, v in calls["race_map"].items()}}
    sel = run(tiny_lmo, reg, store, race_epochs=1, keep=1, train_overrides={"epochs": 3})
    assert sorted(calls["train"][:4]) == sorted((d, t, 1) for d, t in MAP)
    assert calls["train"][4:] == [("maskrcnn", "cutpaste+pbr", None)]
    best = next(c for c in sel.detectors if c.label == "maskrcnn/cutpaste+pbr")
    assert best.race_epochs == 1 and best.map50 == pytest.approx(0.52) and best.final_map50 == pytest.approx(0.72)
    entry = Registry.load(reg, check_plugins=False).entry("lmo-like")
    recs = {(c["detector"], c["trainset"]): c for c in entry.candidates}
    assert {k: v["map50"] for k, v in recs.items()} == pytest.approx(race)
    assert recs["maskrcnn", "cutpaste+pbr"]["final_map50"] == pytest.approx(0.72)
    assert entry.provenance["race_epochs"] == 1
    for d, t in MAP:
        race = json.loads((store / "lmo-like" / d / t / "race.json").read_text())
        assert race["epochs"] == 1 and race["scored_on"] == "val split"
    # Again: the race is on record and the survivor finished, so nothing trains.
    run(tiny_lmo, reg, store, race_epochs=1, keep=1, train_overrides={"epochs": 3})
    assert len(calls["train"]) == 5


def test_a_race_too_close_to_call_races_the_close_candidates_one_more_epoch(tiny_lmo, fakes):
    calls, reg, store = fakes
    # One epoch: RetinaMask narrowly ahead (seed 0's tless-like in the demo); two: Mask R-CNN well ahead.
    calls["race_map"].update({("maskrcnn", "cutpaste+pbr", 1): 0.036, ("retinamask", "cutpaste+pbr", 1): 0.047,
                              ("maskrcnn", "cutpaste+pbr", 2): 0.30, ("retinamask", "cutpaste+pbr", 2): 0.08})
    messages = []
    sel = run(tiny_lmo, reg, store, trainsets=["cutpaste+pbr"], race_epochs=1, keep=1, train_overrides={"epochs": 4},
              echo=messages.append)
    legs = [sorted(calls["train"][:2]), sorted(calls["train"][2:4]), calls["train"][4:]]
    assert legs == [[("maskrcnn", "cutpaste+pbr", 1), ("retinamask", "cutpaste+pbr", 1)],
                    [("maskrcnn", "cutpaste+pbr", 2), ("retinamask", "cutpaste+pbr", 2)],
                    [("maskrcnn", "cutpaste+pbr", None)]]
    assert any("too close to call" in m and "retinamask/cutpaste+pbr 0.047" in m for m in messages)
    cand = {c.detector: c for c in sel.detectors}
    assert sel.winner.candidate is cand["maskrcnn"] and not cand["maskrcnn"].pruned
    assert (cand["maskrcnn"].race_epochs, cand["maskrcnn"].map50, cand["maskrcnn"].final_map50) == (
        2, pytest.approx(0.30), pytest.approx(0.72))
    assert cand["retinamask"].race_epochs == 2 and "0.080 below" in cand["retinamask"].pruned
    race = json.loads((store / "lmo-like" / "retinamask" / "cutpaste+pbr" / "race.json").read_text())
    assert race["epochs"] == 2 and {k: v["map50"] for k, v in race["legs"].items()} == {"1": 0.047, "2": 0.08}
    # Again: both legs are on record, so nothing trains; without the second leg RetinaMask wins.
    run(tiny_lmo, reg, store, trainsets=["cutpaste+pbr"], race_epochs=1, keep=1, train_overrides={"epochs": 4})
    assert len(calls["train"]) == 5
    sel = run(tiny_lmo, reg, store, trainsets=["cutpaste+pbr"], race_epochs=1, keep=1, train_overrides={"epochs": 4},
              settle_legs=0)
    assert sel.winner.candidate.detector == "retinamask"


def test_a_pose_variant_is_a_combination_of_its_own_and_a_winning_one_writes_its_parameters(tiny_lmo, fakes):
    calls, reg, store = fakes
    variants = [{"expand_labels": "true"}, {"expand_labels": "yes", "expand_score": "0.7"}]
    sel = run(tiny_lmo, reg, store, variants=variants, keep=1)
    # Typed by ppf-masked's declaration, scored after the plain plugin.
    assert calls["variants"] == [(("ppf-masked", {"expand_labels": True}),
                                  ("ppf-masked", {"expand_labels": True, "expand_score": 0.7}))]
    assert len(sel.combos) == 6  # (plain, 2 variants) x (none, featurepoint)
    # expand_labels alone adds 0.05: it wins with featurepoint (0.64 + 0.05); the other variant loses 0.1.
    assert sel.winner.label == "maskrcnn/cutpaste+pbr + ppf-masked[expand_labels=true] + featurepoint"
    entry = Registry.load(reg, check_plugins=False).entry("lmo-like")
    assert entry.combination.pose == "ppf-masked"
    assert entry.combination.params == {"pose": {"expand_labels": True}}
    chosen = [c for c in entry.candidates if c.get("chosen")]
    assert len(chosen) == 1 and chosen[0]["pose_params"] == {"expand_labels": True}
    assert sum("pose_params" in c for c in entry.candidates) == 4  # the plain ones carry none
    assert entry.provenance["pose_variants"] == ["ppf-masked[expand_labels=true]",
                                                 "ppf-masked[expand_labels=true,expand_score=0.7]"]
    # --param values stay under a variant's: both go to the registry.
    run(tiny_lmo, reg, store, variants=variants[:1], keep=1, params={"pose": {"rival_iou": "0.6"}})
    entry = Registry.load(reg, check_plugins=False).entry("lmo-like")
    assert entry.combination.params == {"pose": {"rival_iou": 0.6, "expand_labels": True}}
    # Under a budget the slower variant (0.2 s more) loses to the plain plugin.
    sel = run(tiny_lmo, reg, store, variants=variants[:1], keep=1, max_time=0.9)
    assert sel.winner.label == "maskrcnn/cutpaste+pbr + ppf-masked + none" and not sel.winner.pose_params
    assert not Registry.load(reg, check_plugins=False).entry("lmo-like").combination.params


def test_a_bad_pose_variant_fails_before_any_work(tiny_lmo, fakes):
    calls, reg, store = fakes
    with pytest.raises(PosekitError, match="--pose-variant nope=1: none of the pose candidates .ppf-masked. has"):
        run(tiny_lmo, reg, store, variants=[{"nope": "1"}])
    with pytest.raises(PosekitError, match="expand_labels='maybe' is not allowed"):
        run(tiny_lmo, reg, store, variants=[{"expand_labels": "maybe"}])
    with pytest.raises(PosekitError, match="empty"):
        run(tiny_lmo, reg, store, variants=[{}])
    assert not calls["train"]


def test_pinned_entry_is_left_alone(tiny_lmo, fakes):
    calls, reg, store = fakes
    pinned = REG + '\n[datasets.lmo-like]\ndetector = "oracle"  # mine\npose = "ppf-masked"\npinned = true\n'
    reg.write_text(pinned)
    sel = run(tiny_lmo, reg, store)
    assert sel.pinned and not calls["train"] and reg.read_text() == pinned


def test_parameters_go_to_the_candidates_that_declare_them(tiny_lmo, fakes):
    calls, reg, store = fakes
    sel = run(tiny_lmo, reg, store, params={"detector": {"score_threshold": "0.2"}})
    assert all(c.params == {"score_threshold": 0.2} for c in sel.detectors)
    entry = Registry.load(reg, check_plugins=False).entry("lmo-like")
    assert entry.combination.params == {"detector": {"score_threshold": 0.2}}
    with pytest.raises(PosekitError, match="none of the detector candidates .* has a parameter 'nope'"):
        run(tiny_lmo, reg, store, params={"detector": {"nope": "1"}})
    with pytest.raises(PosekitError, match="score_threshold"):
        run(tiny_lmo, reg, store, params={"detector": {"score_threshold": "2"}})


def test_non_trainable_detectors_that_can_run_are_candidates(tiny_lmo, fakes, tmp_path):
    from posekit.detections_io import write_detections
    from posekit.datasets import BopDataset
    from posekit.metrics.detection import split_gt_masks
    from posekit.types import Detection, bbox_from_mask

    calls, reg, store = fakes
    # Without a detections file precomputed cannot run: skipped, with the reason.
    sel = run(tiny_lmo, reg, store, detectors=["maskrcnn", "precomputed"], trainsets=["cutpaste"])
    pre = next(c for c in sel.detectors if c.detector == "precomputed")
    assert "set its 'path' parameter" in pre.skipped
    # With one (here the val split's ground truth), it is scored like any other.
    split = BopDataset(tiny_lmo).split("val")
    dets = {k: [Detection(o, 1.0, m, bbox_from_mask(m)) for o, m, ignore in split_gt_masks(split, *k) if not ignore]
            for k in split.target_keys()}
    write_detections(tmp_path / "val-dets.json", dets, {k: 0.01 for k in dets})
    sel = run(tiny_lmo, reg, store, detectors=["maskrcnn", "precomputed"], trainsets=["cutpaste"],
              params={"detector": {"path": str(tmp_path / "val-dets.json")}})
    pre = next(c for c in sel.detectors if c.detector == "precomputed")
    assert not pre.skipped and pre.map50 == pytest.approx(1.0)
    assert sel.winner.label == "precomputed + ppf-masked + none"
    entry = Registry.load(reg, check_plugins=False).entry("lmo-like")
    assert entry.combination.detector == "precomputed" and entry.combination.trainset is None
    assert entry.combination.params == {"detector": {"path": str(tmp_path / "val-dets.json")}}


def test_oracle_is_never_a_candidate(tiny_lmo, fakes):
    calls, reg, store = fakes
    with pytest.raises(PosekitError, match="reads the ground truth"):
        run(tiny_lmo, reg, store, detectors=["oracle"])
    sel = run(tiny_lmo, reg, store, detectors=None, trainsets=["cutpaste"])
    assert "oracle" not in {c.detector for c in sel.detectors}
    assert {"maskrcnn", "retinamask", "precomputed"} <= {c.detector for c in sel.detectors}


def test_bad_options_fail_before_any_work(tiny_lmo, fakes):
    calls, reg, store = fakes
    with pytest.raises(PosekitError, match="uses no detector"):
        run(tiny_lmo, reg, store, poses=["ppf-full"])
    with pytest.raises(PosekitError, match="no verifier plugin named 'nope'"):
        run(tiny_lmo, reg, store, verifiers=["none", "nope"])
    with pytest.raises(PosekitError, match="--keep"):
        run(tiny_lmo, reg, store, keep=0)
    assert not calls["train"]


def test_without_a_validation_split_the_held_out_map_and_the_symmetry_rule_decide(tmp_path, fakes):
    from tests.training.scenes import make_dataset

    calls, reg, store = fakes
    root = make_dataset(tmp_path / "noval", n_objects=1, width=64, height=48, splits={"train_pbr": 2, "test": 1},
                        per_image=1)
    sel = run(root, reg, store, trainsets=["cutpaste"])
    assert not calls["combos"]  # nothing to score combinations on
    assert sel.winner.label == "maskrcnn/cutpaste + ppf-masked + none"  # equal held-out mAP: the first
    assert all(c.scored_on == "held-out cut-paste images" for c in sel.detectors)
    assert "no validation split" in sel.reason and "not scored" in "\n".join(sel.lines())
    entry = Registry.load(reg, check_plugins=False).entry("noval")
    assert entry.combination.detector == "maskrcnn" and "no validation split" in entry.provenance["selected_by"]
    chosen = next(c for c in entry.candidates if c.get("chosen"))
    assert "ar" not in chosen and chosen["pose"] == "ppf-masked"
