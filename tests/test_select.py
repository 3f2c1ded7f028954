"""posekit select: candidates scored, the best written to registry.toml, pinned entries kept."""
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

    def train(dataset, config, store=None, progress=True, echo=print):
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
