"""posekit select: candidates scored, the best written to registry.toml, pinned entries kept."""
import json
from pathlib import Path

import pytest

from posekit import select as sel
from posekit.registry import Registry
from posekit.training.store import write_meta

REG = """# my notes survive
[defaults]
detector = "oracle"
pose = "ppf-masked"
"""


@pytest.fixture
def fake_training(monkeypatch, tmp_path):
    """Training writes a store entry instantly; scoring returns fixed mAPs per candidate."""
    store = tmp_path / "store"
    scores = {("maskrcnn", "cutpaste"): (0.61, 0.60), ("maskrcnn", "cutpaste+pbr"): (0.72, 0.70),
              ("retinamask", "cutpaste"): (0.55, 0.58), ("retinamask", "cutpaste+pbr"): (0.69, 0.71)}
    trained = []

    def train(dataset, config, store=None, progress=True, echo=print, stop_after=None, resume=True):
        folder = store.entry_dir(dataset.name, config.detector, config.trainset)
        for name in ("weights.pt", "model.onnx"):
            folder.mkdir(parents=True, exist_ok=True)
            (folder / name).write_bytes(b"x")
        write_meta(folder, {"dataset": dataset.name, "detector": config.detector, "trainset": config.trainset,
                            "obj_ids": dataset.obj_ids, "input_size": [320, 240], "spec": {}, "setting": config.setting,
                            "val_map50": 0.5})
        trained.append((config.detector, config.trainset))
        return type("R", (), {"path": folder, "meta": {}})()

    def score(dataset, split_name, detector, model_dir, progress):
        return scores[(detector, Path(model_dir).name)]

    import posekit.training as training

    monkeypatch.setattr(training, "train_detector", train)
    monkeypatch.setattr(sel, "_score_detector", score)
    return store, trained


def test_best_candidate_written_with_scores_and_provenance(tiny_lmo, tmp_path, fake_training):
    store, trained = fake_training
    reg_path = tmp_path / "registry.toml"
    reg_path.write_text(REG)
    result = sel.select(tiny_lmo, reg_path, setting="quick", store=str(store), progress=False, echo=lambda m: None)
    assert len(trained) == 4 and result.written
    assert (result.winner.detector, result.winner.trainset) == ("maskrcnn", "cutpaste+pbr")
    text = reg_path.read_text()
    assert "# my notes survive" in text
    entry = Registry.load(reg_path, check_plugins=False).entry("lmo-like")
    assert entry.combination.detector == "maskrcnn" and entry.combination.trainset == "cutpaste+pbr"
    assert entry.combination.pose == "ppf-masked"
    assert sorted(c["map50"] for c in entry.candidates) == [0.55, 0.61, 0.69, 0.72]
    assert entry.provenance["posekit_version"] and entry.provenance["date"] and entry.provenance["setting"] == "quick"
    # A second selection reuses the store instead of training again.
    again = sel.select(tiny_lmo, reg_path, setting="quick", store=str(store), progress=False, echo=lambda m: None)
    assert len(trained) == 4 and not any(c.trained for c in again.candidates)


def test_pinned_entry_is_left_alone(tiny_lmo, tmp_path, fake_training):
    store, trained = fake_training
    reg_path = tmp_path / "registry.toml"
    pinned = REG + '\n[datasets.lmo-like]\ndetector = "oracle"  # mine\npose = "ppf-masked"\npinned = true\n'
    reg_path.write_text(pinned)
    result = sel.select(tiny_lmo, reg_path, setting="quick", store=str(store), progress=False, echo=lambda m: None)
    assert result.pinned and not trained and reg_path.read_text() == pinned


def test_verifier_chosen_only_where_texture_breaks_a_shape_symmetry(tiny_lmo):
    from posekit.datasets import BopDataset

    assert sel.choose_verifier(BopDataset(tiny_lmo)) == "none"  # lmo-like: no symmetric shapes


def test_train_candidates_trains_only_what_the_store_lacks(tiny_lmo, tmp_path, fake_training):
    store, trained = fake_training
    done = sel.train_candidates([tiny_lmo], setting="quick", jobs=1, store=str(store), progress=False,
                                echo=lambda m: None)
    assert sorted(done) == sorted(("lmo-like", d, t) for d in ("maskrcnn", "retinamask")
                                  for t in ("cutpaste", "cutpaste+pbr"))
    assert len(trained) == 4
    assert sel.train_candidates([tiny_lmo], setting="quick", jobs=1, store=str(store), progress=False) == []
    # select then reuses them all, scoring each
    reg_path = tmp_path / "registry.toml"
    reg_path.write_text(REG)
    result = sel.select(tiny_lmo, reg_path, setting="quick", store=str(store), progress=False, echo=lambda m: None)
    assert len(trained) == 4 and len(result.candidates) == 4 and result.winner.trainset == "cutpaste+pbr"


@pytest.fixture
def fake_race(monkeypatch, tmp_path):
    """Training honours ``stop_after`` (a partial model) and resumes; a finished model scores 0.2 more."""
    store = tmp_path / "store"
    race = {("maskrcnn", "cutpaste"): 0.30, ("maskrcnn", "cutpaste+pbr"): 0.42,
            ("retinamask", "cutpaste"): 0.25, ("retinamask", "cutpaste+pbr"): 0.40}
    calls = []

    def train(dataset, config, store=None, progress=True, echo=print, stop_after=None, resume=True):
        folder = store.entry_dir(dataset.name, config.detector, config.trainset)
        folder.mkdir(parents=True, exist_ok=True)
        for name in ("weights.pt", "model.onnx"):
            (folder / name).write_bytes(b"x")
        complete = stop_after is None or stop_after >= config.epochs
        write_meta(folder, {"dataset": dataset.name, "detector": config.detector, "trainset": config.trainset,
                            "obj_ids": dataset.obj_ids, "input_size": [320, 240], "spec": {}, "setting": config.setting,
                            "val_map50": 0.5, "complete": complete, "config": config.to_dict()})
        calls.append((config.detector, config.trainset, stop_after))
        return type("R", (), {"path": folder, "meta": {}})()

    def score(dataset, split_name, detector, model_dir, progress):
        meta = json.loads((Path(model_dir) / "meta.json").read_text())
        mask = race[(detector, Path(model_dir).name)] + (0.2 if meta["complete"] else 0.0)
        return mask, mask - 0.01

    import posekit.training as training

    monkeypatch.setattr(training, "train_detector", train)
    monkeypatch.setattr(sel, "_score_detector", score)
    return store, calls, race


def test_a_race_trains_every_candidate_briefly_and_only_the_leader_to_the_end(tiny_lmo, tmp_path, fake_race):
    store, calls, race = fake_race
    reg_path = tmp_path / "registry.toml"
    reg_path.write_text(REG)
    result = sel.select(tiny_lmo, reg_path, setting="quick", store=str(store), progress=False, echo=lambda m: None,
                        race_epochs=1)
    pairs = [(d, t) for d in ("maskrcnn", "retinamask") for t in ("cutpaste", "cutpaste+pbr")]
    assert sorted(calls[:4]) == sorted((d, t, 1) for d, t in pairs)  # the race: every candidate, 1 epoch
    assert calls[4:] == [("maskrcnn", "cutpaste+pbr", None)]  # the leader trained on, alone
    win = result.winner
    assert (win.detector, win.trainset) == ("maskrcnn", "cutpaste+pbr") and result.written
    assert win.map50 == pytest.approx(0.42) and win.final_map50 == pytest.approx(0.62)
    entry = Registry.load(reg_path, check_plugins=False).entry("lmo-like")
    assert entry.combination.detector == "maskrcnn" and entry.combination.trainset == "cutpaste+pbr"
    recs = {(c["detector"], c["trainset"]): c for c in entry.candidates}
    assert {k: v["map50"] for k, v in recs.items()} == pytest.approx(race)  # all scored at the same budget
    assert all(c["race_epochs"] == 1 for c in recs.values())
    assert recs["maskrcnn", "cutpaste+pbr"]["final_map50"] == pytest.approx(0.62)
    assert sum("final_map50" in c for c in recs.values()) == 1
    assert "after 1 epoch(s) of every candidate" in entry.provenance["selected_by"]
    for d, t in pairs:
        race_file = json.loads((store / "lmo-like" / d / t / "race.json").read_text())
        assert race_file["epochs"] == 1 and race_file["scored_on"] == "val split"
    # Run again: the race is on record and the leader finished, so nothing trains.
    again = sel.select(tiny_lmo, reg_path, setting="quick", store=str(store), progress=False, echo=lambda m: None,
                       race_epochs=1)
    assert len(calls) == 5 and (again.winner.detector, again.winner.trainset) == ("maskrcnn", "cutpaste+pbr")
    # Other race settings are another race.
    sel.select(tiny_lmo, reg_path, setting="quick", store=str(store), progress=False, echo=lambda m: None,
               race_epochs=2)
    assert [c[2] for c in calls[5:9]] == [2, 2, 2, 2] and calls[9:] == [("maskrcnn", "cutpaste+pbr", None)]


def test_a_race_is_scored_by_map_only(tiny_lmo, tmp_path):
    from posekit.errors import PosekitError

    with pytest.raises(PosekitError, match="--race scores the candidates by mask mAP"):
        sel.select(tiny_lmo, tmp_path / "r.toml", by="ar", race_epochs=1, progress=False)
