"""The candidate loop: every dataset's candidates through training, pruning and combination scoring.

:func:`select` does, for all datasets at once (so that one executor's workers
share the whole work):

1. Detector candidates (:func:`~posekit.selection.candidates.detector_candidates`):
   every trainable detector x training set, and every installed non-trainable
   detector that can run on the dataset.
2. One task per candidate (:func:`~posekit.selection.training.detector_task`):
   train it or find it in the model store, score its mask mAP@0.5 on validation.
   In a race the task trains only the first ``race_epochs`` epochs.
3. Per dataset, prune to the ``keep`` best by mAP (:func:`~posekit.selection.race.prune`).
   Where a race's cut is too close to call (:func:`~posekit.selection.race.unsettled`),
   the candidates near it race one more epoch (up to ``settle_legs`` times) and are
   pruned again; then the survivors train on to the end (the same task, no epoch limit).
4. One task per survivor (:func:`~posekit.selection.scoring.score_combinations`):
   AR and time per image of each pose plugin (and pose variant) x verifier with it,
   on validation.
5. Per dataset, :func:`~posekit.selection.records.choose` the winner (best AR,
   under ``max_time`` s per image when given) and write registry.toml.

Every task goes through one executor (:mod:`posekit.executors`): here, over local
processes or over a Ray cluster, one task per candidate. A task lost with its
worker is run again on a fresh one and resumes training from the candidate's last
epoch checkpoint.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..datasets import BopDataset
from ..errors import PluginError, PosekitError
from ..executors import WorkerLost
from ..registry import Registry
from .candidates import (TRAINSETS, ComboScore, DetectorCandidate, detector_candidates, pose_variants, route_params,
                         scored_poses, variant_label)
from .race import prune, unsettled
from .records import Selection, choose, write_selection
from .scoring import ComboJob, score_combinations, val_split
from .training import DetectorJob, clear_training, detector_task, job_cost, train_config

__all__ = ["select", "SelectionError", "choose_verifier"]


#: A slower combination must beat a faster one's validation AR by more than this. On the demo's 3
#: validation images, ppf-masked[expand_labels=true] scored icbin-like 0.682 against 0.681, for
#: 0.07 s more per image (demo seed 0); on 20 test images it was 0.701 both ways.
MIN_GAIN = 0.005


class SelectionError(PosekitError):
    """A selection cannot be made as asked (no candidate, bad option)."""


def choose_verifier(dataset: BopDataset, verifiers: Sequence[str] = ("none", "featurepoint")) -> str:
    """Without validation data: ``featurepoint`` where a textured object's shape has symmetries its texture breaks.

    That is when the geometric (shape-only) symmetries list more poses than the
    evaluation's texture-aware ones: the case the paper's symmetry resolver is for (YCB-V).
    Otherwise the first of ``verifiers``.
    """
    if "featurepoint" in verifiers:
        for model in dataset.models().values():
            geo = model.geometric_symmetries
            if geo is not None and len(geo) > len(model.symmetries) and model.mesh.is_textured:
                return "featurepoint"
    return verifiers[0]


def _typed(kind: str, routed: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Each plugin's parameters parsed against its declaration (errors before any work)."""
    from ..manager import get_record

    out = {}
    for name, values in routed.items():
        record = get_record(kind, name)
        resolved = record.params.resolve(values, owner=f"{kind} plugin {name!r}")
        out[name] = {k: resolved[k] for k in values}
    return out


def _check_plugins(specs: Sequence[tuple[str, Mapping[str, Any]]], verifiers: Sequence[str],
                   params: Mapping[str, Mapping[str, Any]]) -> None:
    """Build every (pose, variant) and verifier once with its parameters: bad names and values fail here."""
    from ..manager import get_plugin

    for pose, variant in specs:
        plugin = get_plugin("pose", pose, **{**params["pose"].get(pose, {}), **variant})
        if not getattr(plugin, "wants_detections", True):
            raise SelectionError(f"pose plugin {pose!r} uses no detector; select scores detector x pose x verifier: "
                                 "give --poses that take detections (e.g. ppf-masked)")
    for verifier in verifiers:
        get_plugin("verifier", verifier, **params["verifier"].get(verifier, {}))


def select(
    roots: Iterable[str | Path],
    registry_path: str | Path,
    *,
    detectors: Sequence[str] | None = None,
    trainsets: Sequence[str] = TRAINSETS,
    poses: Sequence[str] = ("ppf-masked",),
    verifiers: Sequence[str] = ("none", "featurepoint"),
    params: Mapping[str, Mapping[str, Any]] | None = None,
    variants: Sequence[Mapping[str, Any]] = (),
    setting: str = "full",
    train_overrides: Mapping[str, Any] | None = None,
    keep: int = 2,
    max_time: float | None = None,
    min_gain: float = MIN_GAIN,
    race_epochs: int | None = None,
    settle_legs: int = 1,
    val_images: int | None = None,
    retrain: bool = False,
    store: str | Path | None = None,
    device: str = "cpu",
    executor=None,
    work_dir: str | Path = "results/select",
    quiet: bool = False,
    echo: Callable[[str], None] = print,
) -> list[Selection]:
    """Select a detector x pose x verifier combination per dataset and write it to the registry.

    Args:
        roots: dataset folders.
        registry_path: registry.toml to update (pinned entries are left alone; a missing file is created).
        detectors: detector plugins (None: every trainable one and every selectable non-trainable one).
        trainsets: training sets of the trainable detectors.
        poses, verifiers: plugin names; every combination with each surviving detector is scored.
        params: kind ("detector", "pose", "verifier") -> key -> value: given to every candidate
            plugin of that kind that declares the key.
        variants: pose variants, each key -> value: every candidate pose plugin that declares
            all its keys is also scored with them set (on top of ``params``), as a combination of
            its own; e.g. ``[{"expand_labels": True}]`` lets the validation AR decide whether
            ``ppf-masked`` searches regions as the objects their labels miss.
        setting: "quick" or "full" training; train_overrides: TrainConfig fields changed from it.
        keep: detectors (by validation mAP@0.5) whose combinations are scored.
        max_time: choose the best AR among the combinations under this many seconds per image.
        min_gain: a slower combination must beat a faster one's validation AR by more than this.
        race_epochs: race: every trainable candidate trains this many epochs first, only the
            ``keep`` best train on to the end.
        settle_legs: at most this many more race legs, one epoch longer each, for the candidates
            of a dataset whose last leg was unsettled (:func:`~posekit.selection.race.unsettled`).
        val_images: score combinations on the first N validation images (None: all).
        retrain: train every candidate again, ignoring the model store and checkpoints.
        store: the model store folder (None: $POSEKIT_STORE or ~/.cache/posekit/models).
        device: torch device of the training.
        executor: where the tasks run (a :class:`posekit.executors.Executor`; None: here).
        work_dir: where each combination's validation results CSV goes.
        quiet: no progress lines from the tasks.
        echo: where the driver's messages go.

    Returns:
        One :class:`~posekit.selection.records.Selection` per dataset.

    Raises:
        PosekitError: unknown plugins or parameters, bad options, or no candidate on a dataset.
    """
    from ..executors import LocalExecutor

    if keep < 1:
        raise SelectionError(f"--keep must be at least 1, got {keep}")
    if race_epochs is not None and race_epochs < 1:
        raise SelectionError(f"--race must be at least 1 epoch, got {race_epochs}")
    if not 0 <= min_gain < 1:
        raise SelectionError(f"--min-gain must be an AR difference in [0, 1), got {min_gain}")
    if max_time is not None and not max_time > 0:
        raise SelectionError(f"--max-time must be a positive number of seconds, got {max_time}")
    if not poses or not verifiers:
        raise SelectionError("give at least one pose plugin (--poses) and one verifier (--verifiers)")
    executor = executor if executor is not None else LocalExecutor()
    given = {kind: dict((params or {}).get(kind, {})) for kind in ("detector", "pose", "verifier")}
    plugin_params = {"pose": _typed("pose", route_params("pose", given["pose"], poses)),
                     "verifier": _typed("verifier", route_params("verifier", given["verifier"], verifiers))}
    try:
        pose_specs = pose_variants(variants, poses)
    except PosekitError as exc:
        raise SelectionError(str(exc)) from None
    _check_plugins(scored_poses(poses, pose_specs), verifiers, plugin_params)
    registry = Registry.load(registry_path)
    overrides = {k: v for k, v in (train_overrides or {}).items() if v is not None}
    loop = _Loop(setting, overrides, device, str(store) if store else "", quiet, executor, echo)
    selections: list[Selection] = []
    for root in roots:
        dataset = BopDataset(root)
        sel = Selection(dataset.name, str(root))
        selections.append(sel)
        current = registry.entry(dataset.name)
        if current is not None and current.pinned:
            sel.pinned = True
            echo(f"{dataset.name}: registry entry is pinned: left unchanged")
            continue
        scored_on = val_split(dataset)
        if scored_on is not None:  # depth in the wrong unit fails the scoring: say so before minutes of training
            dataset.split(scored_on).check_depth_scale()
        cands = detector_candidates(dataset, str(root), detectors, trainsets, echo)
        names = list(dict.fromkeys(c.detector for c in cands))
        det_params = _typed("detector", route_params("detector", given["detector"], names))
        for c in cands:
            c.params = dict(det_params.get(c.detector, {}))
        sel.detectors = cands
        sel.params = {"detector": det_params, **plugin_params}
        if not any(not c.skipped for c in cands):
            raise SelectionError(f"{dataset.root}: no detector candidate can be scored "
                                 f"(detectors {names}, training sets {list(trainsets)})")
    active = [s for s in selections if not s.pinned]
    if retrain:
        loop.forget([c for s in active for c in s.detectors if c.trainable and not c.skipped])
    # 2. train (or the race's first leg) and score every candidate
    loop.detectors([c for s in active for c in s.detectors if not c.skipped], race_epochs)
    # 3. prune; a race's survivors train on to the end
    survivors: dict[str, list[DetectorCandidate]] = {}
    for sel in active:
        survivors[sel.dataset] = prune(sel.detectors, keep)
        if not survivors[sel.dataset]:
            reasons = "; ".join(f"{c.label}: {c.skipped}" for c in sel.detectors) or "none"
            raise SelectionError(f"{sel.dataset}: no detector candidate could be scored ({reasons})")
    if race_epochs is not None:
        _settle(loop, active, survivors, keep, race_epochs, settle_legs, echo)
        loop.finish([c for s in active for c in survivors[s.dataset] if c.race_epochs is not None])
    # 4. the survivors' combinations, scored on validation
    with_val = [s for s in active if val_split(BopDataset(s.root)) is not None]
    jobs = [(sel, c) for sel in with_val for c in survivors[sel.dataset]]
    scored = loop.combinations([c for _, c in jobs], poses, verifiers, plugin_params, val_images, Path(work_dir),
                               pose_specs)
    for (sel, _), scores in zip(jobs, scored, strict=True):
        sel.combos += scores
    # 5. choose and write
    settings = {"setting": setting, "keep": keep, "max_time": max_time, "min_gain": min_gain,
                "race_epochs": race_epochs, "val_images": val_images, "poses": ",".join(poses),
                "verifiers": ",".join(verifiers),
                "pose_variants": [variant_label(p, v) for p, v in pose_specs] or None,
                "timed_on": _timed_on(executor)}
    for sel in active:
        if sel in with_val:
            sel.winner, sel.reason = choose(sel.combos, max_time, min_gain)
        else:
            sel.winner, sel.reason = _without_val(sel, survivors[sel.dataset][0], poses, verifiers)
        if sel.winner is None:
            raise SelectionError(f"{sel.dataset}: {sel.reason}")
        write_selection(registry, sel, settings)
    return selections


def _settle(loop: _Loop, active: Sequence[Selection], survivors: dict[str, list[DetectorCandidate]], keep: int,
            race_epochs: int, legs: int, echo: Callable[[str], None]) -> None:
    """More race legs where one cannot separate the candidates at the cut; updates ``survivors``."""
    epochs = race_epochs
    for _ in range(legs):
        close = {s.dataset: unsettled(s.detectors, survivors[s.dataset]) for s in active}
        close = {name: group for name, group in close.items() if group}
        if not close:
            return
        epochs += 1
        for name, group in close.items():
            scores = ", ".join(f"{c.label} {c.map50:.3f}" for c in group)
            echo(f"{name}: the race is too close to call (mask mAP@0.5 {scores}): {epochs} epochs for these")
        loop.detectors([c for group in close.values() for c in group if c.race_epochs is not None], epochs)
        for name, group in close.items():
            for c in group:
                c.pruned = ""
            survivors[name] = prune(group, keep)


def _timed_on(executor) -> str:
    """Where the times per image were measured, for the registry's provenance."""
    import os

    threads = getattr(executor, "threads", None)
    where = f"{executor.name} executor" + (f", {threads} CPU thread(s) per worker" if threads else "")
    return f"{where}, on a machine with {os.cpu_count()} CPUs"


def _without_val(sel: Selection, best: DetectorCandidate, poses: Sequence[str], verifiers: Sequence[str]
                 ) -> tuple[ComboScore, str]:
    """No validation split with ground truth: the detector of best held-out mAP, the first pose, the verifier rule."""
    dataset = BopDataset(best.root)
    combo = ComboScore(best, poses[0], choose_verifier(dataset, verifiers))
    sel.combos.append(combo)
    return combo, (f"no validation split with ground truth: detector by mask mAP@0.5 on the {best.scored_on}, "
                   f"pose {poses[0]} (the first asked for), verifier by the shape/texture symmetry rule")


class _Loop:
    """The executor-side half of :func:`select`: tasks out, results into the candidates."""

    def __init__(self, setting: str, overrides: dict[str, Any], device: str, store: str, quiet: bool, executor,
                 echo: Callable[[str], None]) -> None:
        self.setting, self.overrides, self.device, self.store = setting, overrides, device, store
        self.quiet, self.executor, self.echo = quiet, executor, echo

    def _job(self, c: DetectorCandidate, stop_after: int | None) -> DetectorJob:
        return DetectorJob(c.root, c.detector, c.trainset, dict(c.params), self.setting, self.overrides, self.device,
                           self.store, stop_after, self.quiet)

    def forget(self, cands: Sequence[DetectorCandidate]) -> None:
        """``--retrain``: the candidates' model folders lose their model, checkpoint and race score."""
        from ..training import ModelStore

        store = ModelStore(self.store or None)
        for c in cands:
            clear_training(store.entry_dir(c.dataset, c.detector, c.trainset))

    def detectors(self, cands: Sequence[DetectorCandidate], race_epochs: int | None) -> None:
        """Train and score every candidate (a race's first leg with ``race_epochs``)."""
        jobs = []
        for c in cands:
            stop = None
            if c.trainable and race_epochs is not None:
                epochs = train_config(self._job(c, None)).epochs
                stop = race_epochs if race_epochs < epochs else None
            c.race_epochs = stop
            jobs.append(self._job(c, stop))
        self._run(cands, jobs, "trained and scored")

    def finish(self, cands: Sequence[DetectorCandidate]) -> None:
        """A race's survivors: train on to the end, score again (their final scores)."""
        raced = {id(c): (c.map50, c.box_map50, c.scored_on) for c in cands}
        self._run(cands, [self._job(c, None) for c in cands], "trained to the end and scored")
        for c in cands:
            c.final_map50, c.final_box_map50 = c.map50, c.box_map50
            c.map50, c.box_map50, c.scored_on = raced[id(c)]

    def _run(self, cands: Sequence[DetectorCandidate], jobs: Sequence[DetectorJob], what: str) -> None:
        if not jobs:
            return
        # Longest first, so no worker idles at the end while another trains a long job started last.
        order = sorted(range(len(jobs)), key=lambda i: -job_cost(jobs[i]))
        for out in self.executor.map(detector_task, [jobs[i] for i in order]):
            c = cands[order[out.index]]
            try:
                res = out.result()
            except (PosekitError, WorkerLost) as exc:
                c.skipped = str(exc)
                self.echo(f"{c.dataset}: {c.label} skipped: {exc}")
                continue
            if "skipped" in res:
                c.skipped = res["skipped"]
                self.echo(f"{c.dataset}: {c.label} skipped: {c.skipped}")
                continue
            c.map50, c.box_map50, c.scored_on = float(res["map50"]), float(res["box_map50"]), res["scored_on"]
            c.model = res["model"] or c.model
            c.trained = c.trained or bool(res["trained"])
            c.seconds += float(res["seconds"])
            retried = f" ({out.attempts} attempts)" if out.attempts > 1 else ""
            self.echo(f"{c.dataset}: {c.label} {what}: mask mAP@0.5 {c.map50:.3f} (box {c.box_map50:.3f}) on the "
                      f"{c.scored_on}{retried}")

    def combinations(self, cands: Sequence[DetectorCandidate], poses: Sequence[str], verifiers: Sequence[str],
                     params: Mapping[str, Mapping[str, Any]], limit: int | None, work_dir: Path,
                     variants: Sequence[tuple[str, Mapping[str, Any]]] = ()) -> list[list[ComboScore]]:
        """Score every pose (and pose variant) x verifier with each candidate; the scores per candidate, in order."""
        jobs = [ComboJob(c.root, val_split(BopDataset(c.root)) or "val", c.detector, c.run_params(), c.label,
                         tuple(poses), tuple(verifiers), dict(params["pose"]), dict(params["verifier"]),
                         tuple((p, dict(v)) for p, v in variants), limit, str(work_dir), self.quiet) for c in cands]
        out: list[list[ComboScore]] = [[] for _ in cands]
        for res in self.executor.map(score_combinations, jobs):
            c = cands[res.index]
            try:
                rows = res.result()
            except PosekitError as exc:
                raise PluginError(f"{c.dataset}: scoring the combinations of {c.label} failed: {exc}") from exc
            out[res.index] = [ComboScore(c, r["pose"], r["verifier"], r["ar"], r["ar_vsd"], r["ar_mssd"], r["ar_mspd"],
                                         r["time_per_image"], dict(r["stage_seconds"]), r["images"], r["skipped"],
                                         r["results"], dict(r.get("pose_params", {}))) for r in rows]
            for s in out[res.index]:
                self.echo(f"{c.dataset}: {s.label}: AR {s.ar:.3f}, {s.time_per_image:.2f} s per image "
                          f"({s.images} val images)")
        return out
