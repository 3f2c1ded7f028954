"""Pruning by mask mAP@0.5, and the race's records.

Selection prunes the detector candidates of a dataset by validation mask
mAP@0.5 (cheap: one detection pass) before the costly combination scoring:
the ``keep`` best go on. With ``race_epochs`` (``posekit select --race N``)
the cut comes earlier, a successive halving with one cut: every candidate
trains only the first N epochs of the same schedule and is scored at that
equal budget, and only the survivors train on to the end. The losers'
remaining epochs, most of the training time, are saved. A leg that cannot
separate the candidates at the cut (:func:`unsettled`: one cut within
:data:`SETTLE_RATIO` of the last survivor's mAP) is followed by another, one
epoch longer, for those candidates only. Each raced candidate's score after
every leg is kept in its model folder's ``race.json`` (with the settings'
digest), so a rerun with the same settings does not race again.
"""
from __future__ import annotations

import datetime
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .candidates import DetectorCandidate

__all__ = ["RACE_FILE", "TIE_MARGIN", "SETTLE_RATIO", "race_record", "write_race_record", "prune", "unsettled"]

RACE_FILE = "race.json"


def _read(folder: Path) -> dict[str, Any] | None:
    try:
        rec = json.loads((folder / RACE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def race_record(folder: Path, digest: str, epochs: int) -> dict[str, Any] | None:
    """The candidate's race score in ``folder`` when it was raced with these settings for ``epochs``."""
    rec = _read(folder)
    if rec is None or rec.get("digest") != digest:
        return None
    leg = rec.get("legs", {}).get(str(epochs))
    if isinstance(leg, dict):
        return {"digest": digest, "epochs": epochs, **leg}
    return rec if rec.get("epochs") == epochs else None  # a record of one leg (before legs were kept)


def write_race_record(folder: Path, digest: str, epochs: int, map50: float, box_map50: float,
                      scored_on: str) -> None:
    """Record a race score in ``folder`` (atomically): the latest leg on top, every leg of these settings in ``legs``."""
    from ..fileio import atomic_write

    leg = {"map50": round(map50, 6), "box_map50": round(box_map50, 6), "scored_on": scored_on,
           "date": datetime.datetime.now().isoformat(timespec="seconds")}
    old = _read(folder)
    legs = dict(old.get("legs", {})) if old is not None and old.get("digest") == digest else {}
    legs[str(epochs)] = leg
    atomic_write(folder / RACE_FILE, json.dumps({"digest": digest, "epochs": epochs, **leg, "legs": legs},
                                                indent=2) + "\n")


#: Mask mAP@0.5 differences up to this count as ties. A race scores on a few validation images
#: after one epoch, where 0.000 against 0.005 says nothing; a tie goes to the earlier candidate
#: (the order of ``--detectors``: Mask R-CNN, the paper's detector and the cheaper to train, first).
TIE_MARGIN = 0.01

#: A leg is unsettled when a raced candidate below the cut scored at least this share of the last
#: survivor's mask mAP@0.5: then those candidates race one more epoch. Seed 0 of the demo had
#: tless-like at RetinaMask 0.047 against Mask R-CNN 0.036 after one epoch; six epochs gave
#: RetinaMask 0.09 and Mask R-CNN 0.35 on the training's own validation images.
SETTLE_RATIO = 0.75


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


def unsettled(candidates: Sequence[DetectorCandidate], survivors: Sequence[DetectorCandidate],
              ratio: float = SETTLE_RATIO) -> list[DetectorCandidate]:
    """The candidates a race leg could not separate: none when every raced candidate it cut scored
    below ``ratio`` times the last survivor's mask mAP@0.5, else the survivors and those that did not.

    Only candidates still partly trained (``race_epochs`` set) count as cut within reach; the
    survivors come back whatever they are, so that :func:`prune` can rank the group again.
    """
    if not survivors:
        return []
    cut = survivors[-1]
    close = [c for c in candidates if c.pruned and not c.skipped and c.race_epochs is not None
             and c.map50 >= ratio * cut.map50]
    return [c for c in candidates if c in survivors or c in close] if close else []
