"""Automatic selection of a detector x pose x verifier combination per dataset, as the paper did.

``posekit select`` trains (or takes from the model store) every trainable
detector x training set, adds the installed non-trainable detectors that can run
on the dataset, prunes them by mask mAP@0.5 on the validation split, scores the
survivors' combinations with each pose plugin and verifier by AR and time per
image on validation, and writes the best (under a time budget when given) to
registry.toml with every combination's scores.

Modules: :mod:`.candidates` (what is scored), :mod:`.training` (the detector
tasks: train or reuse, then mAP), :mod:`.race` (pruning and the race's records),
:mod:`.scoring` (mAP, and the combination task: AR and time per image),
:mod:`.records` (the choice and the registry entry), :mod:`.loop` (the one
candidate loop).
"""
from __future__ import annotations

from .candidates import TRAINSETS, ComboScore, DetectorCandidate
from .records import Selection, choose
from .loop import SelectionError, choose_verifier, select

__all__ = ["select", "Selection", "SelectionError", "DetectorCandidate", "ComboScore", "choose", "choose_verifier",
           "TRAINSETS"]
