"""Pruning by mask mAP@0.5, and the race's records.

Selection prunes the detector candidates of a dataset by validation mask
mAP@0.5 (cheap: one detection pass) before the costly combination scoring:
the ``keep`` best go on. With ``race_epochs`` (``posekit select --race N``)
the cut comes earlier, a successive halving with one cut: every candidate
trains only the first N epochs of the same schedule and is scored at that
equal budget, and only the survivors train on to the end. The losers'
remaining epochs, most of the training time, are saved. Each raced
candidate's score is kept in its model folder's ``race.json`` (with the
settings' digest), so a rerun with the same settings does not race again.
"""
from __future__ import annotations

import datetime
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .candidates import DetectorCandidate

__all__ = ["RACE_FILE", "TIE_MARGIN", "race_record", "write_race_record", "prune"]

RACE_FILE = "race.json"


def race_record(folder: Path, digest: str, epochs: int) -> dict[str, Any] | None:
    """The candidate's race score in ``folder`` when it was raced with these settings for ``epochs``."""
    try:
        rec = json.loads((folder / RACE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("digest") == digest and rec.get("epochs") == epochs else None


def write_race_record(folder: Path, digest: str, epochs: int, map50: float, box_map50: float,
                      scored_on: str) -> None:
    """Record a race score in ``folder`` (atomically)."""
    from ..fileio import atomic_write

    atomic_write(folder / RACE_FILE, json.dumps({
        "digest": digest, "epochs": epochs, "map50": round(map50, 6), "box_map50": round(box_map50, 6),
        "scored_on": scored_on, "date": datetime.datetime.now().isoformat(timespec="seconds")}, indent=2) + "\n")


#: Mask mAP@0.5 differences up to this count as ties. A race scores on a few validation images
#: after one epoch, where 0.000 against 0.005 says nothing; a tie goes to the earlier candidate
#: (the order of ``--detectors``: Mask R-CNN, the paper's detector and the cheaper to train, first).
TIE_MARGIN = 0.01


def prune(candidates: Sequence[DetectorCandidate], keep: int, tie: float = TIE_MARGIN) -> list[DetectorCandidate]:
    """The ``keep`` scored candidates of best (mask, box) mAP@0.5; the others get their ``pruned`` reason.

    Candidates whose mask mAP@0.5 is within ``tie`` of the best remaining one tie with it,
    and ties keep the earlier candidate (the order of ``--detectors`` and ``--trainsets``).
    """
    def ties(c: DetectorCandidate, other: DetectorCandidate) -> bool:
        return tie > 0 and c.map50 >= other.map50 - tie

    remaining = [c for c in candidates if not c.skipped]
    ranked: list[DetectorCandidate] = []
    while remaining:
        best = max(remaining, key=lambda c: c.rank_key)  # max: the first of equal keys
        pick = next(c for c in remaining if c is best or ties(c, best))
        ranked.append(pick)
        remaining.remove(pick)
    survivors = ranked[:keep]
    if survivors:
        cut = survivors[-1]
        for c in ranked[keep:]:
            why = f"tied (within {tie}) with" if ties(c, cut) else "below"
            c.pruned = (f"mask mAP@0.5 {c.map50:.3f} {why} the {keep} best (cut at {cut.label}: "
                        f"{cut.map50:.3f})")
    return survivors
