"""What the selector scores: detector candidates, and combinations of a detector with a pose and a verifier.

A :class:`DetectorCandidate` is one trainable detector trained on one training set
(``maskrcnn`` on ``cutpaste+pbr``), or one installed non-trainable detector that can
run on the dataset (``precomputed`` with a detections file). A :class:`ComboScore`
is one detector candidate with one pose plugin and one verifier, scored on the
validation split. Both are plain data: the candidate loop
(:mod:`posekit.selection.loop`) fills them in from the tasks' results, and the
registry writer (:mod:`posekit.selection.records`) records them.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..datasets import BopDataset
from ..errors import PluginError

__all__ = ["DetectorCandidate", "ComboScore", "detector_candidates", "route_params", "pose_variants", "scored_poses",
           "variant_label", "TRAINSETS"]

#: Training sets of a trainable detector: the paper's cut-and-paste images, optionally with train_pbr.
TRAINSETS = ("cutpaste", "cutpaste+pbr")


@dataclass
class DetectorCandidate:
    """One detector the selector considers on one dataset.

    Attributes:
        root: the dataset folder.
        dataset: its name.
        detector: the detector plugin's name.
        trainset: the training set of a trainable detector; None for a non-trainable one.
        params: the detector's parameters given on the command line (those it declares).
        model: a trainable detector's model folder once trained or found in the store.
        map50, box_map50: mask and box mAP@0.5 on the validation images (-1: not scored).
        scored_on: where those were measured ("val split", "held-out cut-paste images").
        trained: whether this selection trained it (False: from the model store, or not trainable).
        race_epochs: scored after this many epochs (a race); None: fully trained.
        final_map50, final_box_map50: a race survivor's scores once trained to the end.
        seconds: training seconds spent by this selection.
        skipped: why the candidate was not scored ("" when it was).
        pruned: why it did not go on to combination scoring ("" when it did).
    """

    root: str
    dataset: str
    detector: str
    trainset: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    model: str = ""
    map50: float = -1.0
    box_map50: float = -1.0
    scored_on: str = ""
    trained: bool = False
    race_epochs: int | None = None
    final_map50: float | None = None
    final_box_map50: float | None = None
    seconds: float = 0.0
    skipped: str = ""
    pruned: str = ""

    @property
    def trainable(self) -> bool:
        return self.trainset is not None

    @property
    def label(self) -> str:
        """``maskrcnn/cutpaste+pbr``, or the plugin name of a non-trainable detector."""
        return f"{self.detector}/{self.trainset}" if self.trainable else self.detector

    @property
    def rank_key(self) -> tuple[float, float]:
        """What pruning sorts by: mask mAP@0.5, then box mAP@0.5 (the race's scores in a race)."""
        return (self.map50, self.box_map50)

    def run_params(self) -> dict[str, Any]:
        """The detector's parameters to run this candidate (its model folder for a trainable one)."""
        out = dict(self.params)
        if self.trainable and self.model:
            out["model"] = self.model
        return out


@dataclass
class ComboScore:
    """One detector candidate with one pose plugin and one verifier, scored on validation.

    Attributes:
        candidate: the detector candidate.
        pose, verifier: the plugin names.
        ar, ar_vsd, ar_mssd, ar_mspd: BOP 19 average recalls on the validation images.
        time_per_image: mean seconds per image of detector + pose + verifier.
        stage_seconds: mean seconds per image of each of the three stages.
        images: validation images scored; skipped: images that failed (not in the scores).
        results: the results CSV of the combination on those images.
        pose_params: a pose variant's parameters (``--pose-variant``) on top of the pose
            plugin's own; {} for the plugin as given.
    """

    candidate: DetectorCandidate
    pose: str
    verifier: str
    ar: float = -1.0
    ar_vsd: float = -1.0
    ar_mssd: float = -1.0
    ar_mspd: float = -1.0
    time_per_image: float = -1.0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    images: int = 0
    skipped: int = 0
    results: str = ""
    pose_params: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``maskrcnn/cutpaste+pbr + ppf-masked + none`` (a variant: ``ppf-masked[expand_labels=true]``)."""
        return f"{self.candidate.label} + {variant_label(self.pose, self.pose_params)} + {self.verifier}"


def variant_label(plugin: str, params: Mapping[str, Any]) -> str:
    """``ppf-masked`` or, with a variant's parameters, ``ppf-masked[expand_labels=true,expand_score=0.7]``."""
    if not params:
        return plugin
    def text(v: Any) -> str:
        return str(v).lower() if isinstance(v, bool) else str(v)
    return f"{plugin}[{','.join(f'{k}={text(v)}' for k, v in params.items())}]"


def pose_variants(variants: Sequence[Mapping[str, Any]], poses: Sequence[str]
                  ) -> list[tuple[str, dict[str, Any]]]:
    """(pose plugin, typed parameters) for each ``--pose-variant`` and every candidate pose that declares its keys.

    Args:
        variants: each a dict KEY -> VALUE (strings from the command line, or typed values).
        poses: the candidate pose plugins.

    Raises:
        PluginError: an empty variant, one whose keys no candidate declares all of, or a bad value.
    """
    from ..manager import get_record

    out: list[tuple[str, dict[str, Any]]] = []
    for variant in variants:
        shown = ",".join(f"{k}={v}" for k, v in variant.items())
        if not variant:
            raise PluginError("--pose-variant: empty; give KEY=VALUE[,KEY=VALUE...], e.g. expand_labels=true")
        takers = [p for p in poses if set(variant) <= set(get_record("pose", p).defaults)]
        if not takers:
            raise PluginError(f"--pose-variant {shown}: none of the pose candidates ({', '.join(poses)}) has all of "
                              f"{', '.join(variant)}; `posekit plugins --params` lists their parameters")
        for pose in takers:
            resolved = get_record("pose", pose).params.resolve(dict(variant), owner=f"--pose-variant {shown}")
            typed = {k: resolved[k] for k in variant}
            if (pose, typed) not in out:
                out.append((pose, typed))
    return out


def scored_poses(poses: Sequence[str], variants: Sequence[tuple[str, Mapping[str, Any]]]
                 ) -> list[tuple[str, dict[str, Any]]]:
    """(pose plugin, variant parameters) in scoring order: each plain plugin ({}), then :func:`pose_variants`'."""
    return [(p, {}) for p in poses] + [(p, dict(v)) for p, v in variants]


def route_params(kind: str, given: Mapping[str, Any], names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Give each ``--param KIND.KEY=VALUE`` to every candidate plugin of ``kind`` that declares KEY.

    Args:
        kind: "detector", "pose" or "verifier".
        given: key -> value from the command line.
        names: the candidate plugins of that kind.

    Returns:
        plugin name -> its parameters (values unparsed; building the plugin checks them).

    Raises:
        PluginError: a key that none of the candidates declares.
    """
    from ..manager import get_record

    out: dict[str, dict[str, Any]] = {name: {} for name in names}
    for key, value in given.items():
        takers = [name for name in names if key in get_record(kind, name).defaults]
        if not takers:
            raise PluginError(f"--param {kind}.{key}: none of the {kind} candidates ({', '.join(names) or 'none'}) "
                              f"has a parameter {key!r}; `posekit plugins --params` lists them")
        for name in takers:
            out[name][key] = value
    return out


def detector_candidates(dataset: BopDataset, root: str, detectors: Sequence[str] | None,
                        trainsets: Sequence[str], echo: Callable[[str], None]) -> list[DetectorCandidate]:
    """Every detector candidate of ``dataset``: each trainable detector x training set, then the others.

    Args:
        dataset: the dataset.
        root: its folder as given (kept in the records).
        detectors: detector plugin names; None: every installed trainable detector and every
            selectable non-trainable one (not ``oracle``, which reads the ground truth).
        trainsets: training sets for the trainable ones.
        echo: says which candidates are left out and why.

    Raises:
        PluginError: an unknown detector name, a non-selectable one named, or an unknown training set.
    """
    from ..manager import get_record, list_plugins

    bad = [t for t in trainsets if t not in TRAINSETS]
    if bad:
        raise PluginError(f"unknown training set {bad[0]!r}; use {', '.join(TRAINSETS)}")
    if detectors is None:
        names = [r.name for r in list_plugins("detector") if r.trainable is not None]
        names += [r.name for r in list_plugins("detector") if r.trainable is None and r.selectable]
    else:
        names = list(dict.fromkeys(detectors))
        for name in names:
            if not get_record("detector", name).selectable:
                raise PluginError(f"detector {name!r} reads the ground truth and cannot be a selection candidate")
    out = []
    for name in names:
        record = get_record("detector", name)
        if record.trainable is None:
            out.append(DetectorCandidate(root, dataset.name, name, None))
            continue
        for ts in trainsets:
            cand = DetectorCandidate(root, dataset.name, name, ts)
            if ts == "cutpaste+pbr" and not dataset.has_split("train_pbr"):
                cand.skipped = "no train_pbr split"
                echo(f"{dataset.name}: no train_pbr split, skipping {cand.label}")
            out.append(cand)
    return out
