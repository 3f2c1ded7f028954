"""Pruning by mAP, the race's records, and a real race of two detectors in two worker processes."""
from __future__ import annotations

import json

import pytest

from posekit.selection.candidates import DetectorCandidate
from posekit.selection.race import SETTLE_RATIO, TIE_MARGIN, prune, race_record, unsettled, write_race_record

from ._helpers import TINY


def _cand(det, ts, m, b, skipped=""):
    return DetectorCandidate("r", "d", det, ts, map50=m, box_map50=b, skipped=skipped)


def test_prune_keeps_the_best_by_mask_then_box_map_without_a_tie_margin():
    cands = [_cand("a", "x", 0.5, 0.4), _cand("b", "x", 0.7, 0.1), _cand("c", "x", 0.5, 0.6),
             _cand("d", "x", 0.9, 0.9, skipped="no model")]
    survivors = prune(cands, 2, tie=0.0)
    assert [c.detector for c in survivors] == ["b", "c"]
    assert cands[0].pruned == "mask mAP@0.5 0.500 below the 2 best (cut at c/x: 0.500)"
    assert not cands[1].pruned and not cands[2].pruned and not cands[3].pruned  # skipped ones are not pruned
    assert [c.detector for c in prune(cands, 10, tie=0.0)] == ["b", "c", "a"]
    # Exact ties keep the order of the candidates.
    assert [c.detector for c in prune([_cand("a", "x", 0.5, 0.5), _cand("b", "x", 0.5, 0.5)], 1)] == ["a"]


def test_prune_counts_near_equal_mask_map_as_a_tie_for_the_earlier_candidate():
    assert TIE_MARGIN == 0.01
    # A one-epoch race on few images: 0.000 against 0.005 is noise; the first detector goes on.
    first, second = _cand("maskrcnn", "x", 0.000, 0.010), _cand("retinamask", "x", 0.005, 0.013)
    assert prune([first, second], 1) == [first]
    assert second.pruned == "mask mAP@0.5 0.005 tied (within 0.01) with the 1 best (cut at maskrcnn/x: 0.000)"
    # A clear lead wins whatever the order.
    first, second = _cand("maskrcnn", "x", 0.012, 0.019), _cand("retinamask", "x", 0.047, 0.053)
    assert prune([first, second], 1) == [second]
    assert first.pruned == "mask mAP@0.5 0.012 below the 1 best (cut at retinamask/x: 0.047)"
    # Box mAP breaks no near tie: within the margin, the order decides.
    cands = [_cand("a", "x", 0.5, 0.4), _cand("b", "x", 0.7, 0.1), _cand("c", "x", 0.505, 0.6)]
    assert [c.detector for c in prune(cands, 3)] == ["b", "a", "c"]
    # Ties are taken from the best remaining one, so a chain of small steps cannot drag the pick down.
    chain = [_cand("a", "x", 0.30, 0), _cand("b", "x", 0.308, 0), _cand("c", "x", 0.316, 0)]
    assert [c.detector for c in prune(chain, 3)] == ["b", "c", "a"]


def test_a_leg_is_unsettled_when_a_raced_candidate_was_cut_within_reach():
    assert SETTLE_RATIO == 0.75
    def raced(det, m):
        c = _cand(det, "x", m, m)
        c.race_epochs = 1
        return c

    # 0.036 is 77 % of 0.047: the next leg decides between them.
    cands = [raced("maskrcnn", 0.036), raced("retinamask", 0.047)]
    assert unsettled(cands, prune(cands, 1)) == cands
    # 0.012 against 0.047, 0.30 against 0.41: called.
    for low, high in ((0.012, 0.047), (0.30, 0.41)):
        cands = [raced("maskrcnn", low), raced("retinamask", high)]
        assert unsettled(cands, prune(cands, 1)) == []
    # Of three, the one far below stays out; a fully trained candidate cut close is not raced again.
    cands = [raced("a", 0.40), raced("b", 0.35), raced("c", 0.10)]
    assert unsettled(cands, prune(cands, 1)) == cands[:2]
    done = _cand("d", "x", 0.38, 0.38)
    assert unsettled([cands[0], done], prune([cands[0], done], 1)) == []
    assert unsettled([], []) == []


def test_race_records_match_digest_and_epochs(tmp_path):
    write_race_record(tmp_path, "abc", 1, 0.4123456789, 0.3, "val split")
    rec = race_record(tmp_path, "abc", 1)
    assert rec["map50"] == 0.412346 and rec["scored_on"] == "val split"
    assert race_record(tmp_path, "abc", 2) is None and race_record(tmp_path, "other", 1) is None
    # Every leg of the same settings is kept; other settings start the record again.
    write_race_record(tmp_path, "abc", 2, 0.5, 0.45, "val split")
    assert race_record(tmp_path, "abc", 1)["map50"] == 0.412346 and race_record(tmp_path, "abc", 2)["map50"] == 0.5
    write_race_record(tmp_path, "new", 1, 0.2, 0.2, "val split")
    assert race_record(tmp_path, "abc", 1) is None and race_record(tmp_path, "new", 1)["map50"] == 0.2
    # A record written before legs were kept (one leg, no "legs") still reads.
    (tmp_path / "race.json").write_text(json.dumps({"digest": "abc", "epochs": 1, "map50": 0.3, "box_map50": 0.2,
                                                    "scored_on": "val split"}))
    assert race_record(tmp_path, "abc", 1)["map50"] == 0.3 and race_record(tmp_path, "abc", 2) is None
    (tmp_path / "race.json").write_text("{not json")
    assert race_record(tmp_path, "abc", 1) is None


@pytest.mark.slow
def test_a_real_race_in_two_processes_finishes_only_the_leader(tiny_root, tmp_path):
    from posekit.executors import ProcessExecutor
    from posekit.selection import select

    store, reg = tmp_path / "store", tmp_path / "registry.toml"
    messages = []
    # One leg only (a second one, for a race too close to call, is test_loop's): on TINY's
    # two epochs a second leg would train both to the end.
    (sel,) = select([tiny_root], reg, detectors=["maskrcnn", "retinamask"], trainsets=["cutpaste"],
                    verifiers=["none"], setting="quick", train_overrides=TINY, keep=1, race_epochs=1, val_images=1,
                    settle_legs=0, store=store, executor=ProcessExecutor(workers=2), work_dir=tmp_path / "sel",
                    quiet=True, echo=messages.append)
    folders = {d: store / "tiny" / d / "cutpaste" for d in ("maskrcnn", "retinamask")}
    races = {d: json.loads((f / "race.json").read_text()) for d, f in folders.items()}
    metas = {d: json.loads((f / "meta.json").read_text()) for d, f in folders.items()}
    assert all(r["epochs"] == 1 and 0.0 <= r["map50"] <= 1.0 and r["scored_on"] == "val split" for r in races.values())
    # The leader as prune picks it: the best, unless the earlier detector is within the tie margin of it.
    best = max(races, key=lambda d: (races[d]["map50"], races[d]["box_map50"]))
    leader = next(d for d in ("maskrcnn", "retinamask")
                  if d == best or races[d]["map50"] >= races[best]["map50"] - TIE_MARGIN)
    loser = ({"maskrcnn", "retinamask"} - {leader}).pop()
    assert metas[leader]["complete"] is True and metas[leader]["epochs_run"] == 2
    assert metas[loser]["complete"] is False and metas[loser]["epochs_run"] == 1
    assert sel.winner.candidate.detector == leader and len(sel.combos) == 1
    cand = {c.detector: c for c in sel.detectors}
    assert cand[loser].pruned and cand[leader].final_map50 is not None
    assert cand[leader].map50 == pytest.approx(races[leader]["map50"], abs=1e-6)  # the race's score is kept
    # The loser's race score, written in its worker, is its partial model scored again here.
    from posekit.datasets import BopDataset
    from posekit.selection.scoring import score_detector

    mask, box = score_detector(BopDataset(tiny_root), "val", loser, {"model": str(folders[loser])})
    assert (mask, box) == pytest.approx((races[loser]["map50"], races[loser]["box_map50"]), abs=1e-5)
