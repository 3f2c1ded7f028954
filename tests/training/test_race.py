"""A real race (posekit select --race): two detectors trained side by side in worker processes."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from posekit import select as sel
from posekit.datasets import BopDataset

TINY = dict(backbone="tiny", input_size=(128, 96), images=16, epochs=2, patience=5, batch_size=4, lr=0.01,
            warmup_iters=2, fpn_channels=32, light_heads=True, box_batch=32, mask_batch=8, rpn_post_nms_train=100,
            rpn_post_nms_test=100, crops_per_object=4, crops="train_pbr", max_objects=4, scene_backgrounds=3,
            distractors=3, score_floor=0.0)


@pytest.mark.slow
def test_a_race_in_two_processes_finishes_only_the_leader(tiny_root, tmp_path):
    store = tmp_path / "store"
    messages = []
    done = sel.train_candidates([tiny_root], detectors=("maskrcnn", "retinamask"), trainsets=("cutpaste",),
                                setting="quick", jobs=2, store=str(store), train_overrides=TINY, progress=False,
                                echo=messages.append, race_epochs=1)
    folders = {d: store / "tiny" / d / "cutpaste" for d in ("maskrcnn", "retinamask")}
    races = {d: json.loads((f / "race.json").read_text()) for d, f in folders.items()}
    metas = {d: json.loads((f / "meta.json").read_text()) for d, f in folders.items()}
    assert all(r["epochs"] == 1 and 0.0 <= r["map50"] <= 1.0 and r["scored_on"] == "val split" for r in races.values())
    leader = max(races, key=lambda d: (races[d]["map50"], races[d]["box_map50"]))
    loser = ({"maskrcnn", "retinamask"} - {leader}).pop()
    assert metas[leader]["complete"] is True and metas[leader]["epochs_run"] == 2
    assert metas[loser]["complete"] is False and metas[loser]["epochs_run"] == 1
    assert sorted(done) == [("tiny", "maskrcnn", "cutpaste"), ("tiny", "retinamask", "cutpaste"),
                            ("tiny", leader, "cutpaste")]
    assert sum("trained first 1 epoch of" in m for m in messages) == 2
    # The race score written by the worker is the loser's model scored again here (it did not train on).
    mask, box = sel._score_detector(BopDataset(tiny_root), "val", loser, Path(folders[loser]), progress=False)
    assert (mask, box) == pytest.approx((races[loser]["map50"], races[loser]["box_map50"]), abs=1e-5)
    # Nothing left to do: a second call trains nothing.
    assert sel.train_candidates([tiny_root], detectors=("maskrcnn", "retinamask"), trainsets=("cutpaste",),
                                setting="quick", jobs=2, store=str(store), train_overrides=TINY, progress=False,
                                echo=messages.append, race_epochs=1) == []
