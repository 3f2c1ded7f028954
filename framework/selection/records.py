"""The choice among scored combinations, and what the selector writes to registry.toml.

:func:`choose` picks the combination of best validation AR (``max_time``: among
those whose time per image is under it, the paper's "under 1 s" track;
``min_gain``: the fastest within that much of the best) and says why;
:func:`write_selection` writes the winner to the dataset's registry entry with
every candidate's scores (each combination's AR and time per image, a pose
variant's parameters, each pruned or skipped detector's reason) and the
provenance; a winning pose variant's parameters become the entry's
``params.pose``. A pinned entry is left as the user wrote it.
"""
from __future__ import annotations

import datetime
import platform
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..registry import Combination, DatasetEntry, Registry
from .candidates import ComboScore, DetectorCandidate

__all__ = ["Selection", "choose", "write_selection", "candidate_records"]


@dataclass
class Selection:
    """The selection on one dataset.

    Attributes:
        dataset: the dataset's name; root: its folder.
        detectors: every detector candidate (scored, pruned or skipped).
        combos: every combination scored on validation.
        winner: the chosen combination (None when pinned or nothing could be scored).
        reason: why the winner was chosen, in words.
        params: kind -> plugin name -> the command-line parameters of that plugin.
        written: the registry entry was written; pinned: it is pinned and was left alone.
    """

    dataset: str
    root: str = ""
    detectors: list[DetectorCandidate] = field(default_factory=list)
    combos: list[ComboScore] = field(default_factory=list)
    winner: ComboScore | None = None
    reason: str = ""
    params: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    written: bool = False
    pinned: bool = False

    def lines(self) -> list[str]:
        """The selection as a few lines of text (what ``posekit select`` prints)."""
        if self.pinned:
            return [f"{self.dataset}: registry entry is pinned: left unchanged"]
        out = [f"{self.dataset}: {len(self.detectors)} detector candidates, {len(self.combos)} combinations scored"]
        for c in self.detectors:
            how = "trained" if c.trained else ("from store" if c.trainable else "not trained")
            at = f" after {c.race_epochs} epoch(s)" if c.race_epochs else ""
            final = f"; trained to the end: {c.final_map50:.3f}" if c.final_map50 is not None else ""
            if c.skipped:
                out.append(f"   {c.label:<26} skipped: {c.skipped}")
                continue
            state = f"; pruned: {c.pruned}" if c.pruned else ""
            out.append(f"   {c.label:<26} mask mAP@0.5 {c.map50:.3f}  box {c.box_map50:.3f}  ({how}, scored on "
                       f"{c.scored_on}{at}{final}){state}")
        for s in self.combos:
            mark = "*" if s is self.winner else " "
            scores = (f"AR {s.ar:.3f}  {s.time_per_image:6.2f} s/image  ({s.images} images)" if s.images
                      else "not scored (no validation images)")
            out.append(f" {mark} {s.label:<52} {scores}")
        if self.winner is not None:
            out.append(f"  -> {self.winner.label}: {self.reason}{' (written to registry)' if self.written else ''}")
        return out


def choose(combos: Sequence[ComboScore], max_time: float | None = None, min_gain: float = 0.0
           ) -> tuple[ComboScore | None, str]:
    """The combination of best AR (ties: the faster), under ``max_time`` s per image when given; and why.

    ``min_gain``: a slower combination must beat a faster one's AR by more than this; so the
    fastest within ``min_gain`` of the best AR is chosen (on a few validation images, a pose
    variant 0.001 better for a third more time per image is noise, not a gain). A pose variant
    (``pose_params``) must beat every plain combination by more than ``min_gain``: where it
    changes nothing, the same AR and a time within the noise must not put it in the registry.
    When no combination is under ``max_time``, the fastest is chosen, and the reason says so.
    """
    scored = [c for c in combos if c.images > 0]
    if not scored:
        return None, "no combination could be scored on validation"
    n = scored[0].images

    def best(cands):
        top = max(cands, key=lambda c: (c.ar, -c.time_per_image))
        close = [c for c in cands if c.ar >= top.ar - min_gain]
        plain = [c for c in close if not c.pose_params]  # a pose variant must beat the plain plugin outright
        win = min(plain or close, key=lambda c: (c.time_per_image, -c.ar))
        if win is top:
            return win, ""
        scores = f"{top.label} (AR {top.ar:.3f} at {top.time_per_image:.2f} s)"
        if top.pose_params and not win.pose_params:
            return win, f"; the pose variant {scores} is not more than {min_gain:g} better"
        return win, f"; the fastest within {min_gain:g} of the best, {scores}"
    if max_time is None:
        win, near = best(scored)
        return win, (f"best AR on {n} validation images (AR {win.ar:.3f} at {win.time_per_image:.2f} s per image"
                     f"{near})")
    under = [c for c in scored if c.time_per_image <= max_time]
    if under:
        win, near = best(under)
        return win, (f"best AR on {n} validation images among the {len(under)} of {len(scored)} combinations under "
                     f"{max_time:g} s per image (AR {win.ar:.3f} at {win.time_per_image:.2f} s{near})")
    win = min(scored, key=lambda c: c.time_per_image)
    return win, (f"no combination under {max_time:g} s per image on {n} validation images: the fastest "
                 f"(AR {win.ar:.3f} at {win.time_per_image:.2f} s)")


def _rounded(value: float) -> float:
    return round(float(value), 4)


def _detector_fields(c: DetectorCandidate) -> dict[str, Any]:
    rec: dict[str, Any] = {"detector": c.detector}
    if c.trainset is not None:
        rec["trainset"] = c.trainset
    if c.skipped:
        return {**rec, "skipped": c.skipped}
    rec.update(map50=_rounded(c.map50), box_map50=_rounded(c.box_map50), scored_on=c.scored_on)
    if c.model:
        rec["model"] = c.model
    if c.race_epochs is not None:
        rec["race_epochs"] = c.race_epochs
    if c.final_map50 is not None:
        rec["final_map50"] = _rounded(c.final_map50)
        rec["final_box_map50"] = _rounded(c.final_box_map50 or 0.0)
    return rec


def candidate_records(sel: Selection) -> list[dict[str, Any]]:
    """One record per combination scored (with its detector's scores), then per pruned or skipped detector."""
    out = []
    for s in sel.combos:
        rec = _detector_fields(s.candidate)
        rec.update(pose=s.pose, verifier=s.verifier)
        if s.pose_params:
            rec["pose_params"] = dict(s.pose_params)
        if s.images:
            rec.update(ar=_rounded(s.ar), ar_vsd=_rounded(s.ar_vsd), ar_mssd=_rounded(s.ar_mssd),
                       ar_mspd=_rounded(s.ar_mspd), time_per_image=_rounded(s.time_per_image), val_images=s.images)
        if s.stage_seconds:
            rec["stage_seconds"] = {k: _rounded(v) for k, v in s.stage_seconds.items()}
        if s.skipped:
            rec["skipped_images"] = s.skipped
        rec["chosen"] = s is sel.winner
        out.append(rec)
    for c in sel.detectors:
        if c.skipped or c.pruned:
            rec = _detector_fields(c)
            if c.pruned:
                rec["pruned"] = c.pruned
            out.append(rec)
    return out


def _provenance(sel: Selection, settings: Mapping[str, Any]) -> dict[str, Any]:
    from .. import __version__

    prov: dict[str, Any] = {"posekit_version": __version__, "date": datetime.date.today().isoformat(),
                            "selected_by": sel.reason}
    prov.update({k: v for k, v in settings.items() if v is not None})
    prov["python"] = platform.python_version()
    try:
        import torch
        import torchvision

        prov["torch"], prov["torchvision"] = torch.__version__, torchvision.__version__
    except ImportError:  # pragma: no cover
        pass
    return prov


def write_selection(registry: Registry, sel: Selection, settings: Mapping[str, Any]) -> bool:
    """Write ``sel``'s winner, every candidate's record and the provenance; False (nothing written) if pinned.

    Args:
        registry: the registry (saved here when written).
        sel: a selection with a winner.
        settings: what else the provenance records (setting, max_time, keep, race_epochs, ...).
    """
    win = sel.winner
    assert win is not None
    chosen = {"detector": win.candidate.detector, "pose": win.pose, "verifier": win.verifier}
    params = {kind: dict(sel.params.get(kind, {}).get(name, {})) for kind, name in chosen.items()}
    params["pose"].update(win.pose_params)  # a pose variant's parameters, on top of --param's
    combo = Combination(chosen["detector"], chosen["pose"], chosen["verifier"],
                        params={k: v for k, v in params.items() if v}, trainset=win.candidate.trainset)
    entry = DatasetEntry(combo, False, tuple(candidate_records(sel)), _provenance(sel, settings))
    sel.written = registry.set_entry(sel.dataset, entry)
    if sel.written:
        registry.save()
    return sel.written
