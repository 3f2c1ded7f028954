"""BOP 19 evaluation of a results file on a dataset split: AR = mean(AR_VSD, AR_MSSD, AR_MSPD).

The protocol, as bop_toolkit's eval_bop19_pose.py:

- Targets: test_targets_bop19.json (or, without one, every GT object of every
  image). A GT instance is a target when its object is a target of the image
  and it is at least 10 % visible (unknown visibility counts as visible); per
  image and object at most ``inst_count`` instances, the most visible first.
- Estimates: per image and target object, the ``inst_count`` with the highest
  score (at most as many as it has target instances); estimates of other
  objects or images are ignored.
- Errors of each estimate against every GT instance of its object: VSD (10
  taus), MSSD / diameter, MSPD * 640 / image width.
- Greedy matching per criterion, recall = matched targets / targets over the
  whole split, AR of an error = mean recall over its criteria.
- Time: the mean of the results' per-image time, -1 when any image's is unknown.
"""
from __future__ import annotations

import math
import warnings
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..datasets import BopDataset, BopSplit, GtInstance
from ..geometry import likely_unit
from ..errors import DatasetError
from ..results import ResultRow
from ..types import ObjectModel, Pose
from .pose_errors import mspd_matrix, mssd_matrix
from .recall import MSPD_THRESHOLDS, MSSD_THRESHOLDS, VSD_TAUS, RecallCounter
from .vsd import VsdRenderer, vsd_delta

__all__ = [
    "MIN_VISIB_FRACT",
    "EvalResult",
    "ResultsCheck",
    "check_results",
    "core_average",
    "evaluate",
    "evaluate_rows",
    "time_per_image",
]

#: GT instances less visible than this are not targets (BOP's visib_gt_min).
MIN_VISIB_FRACT = 0.1


@dataclass(frozen=True)
class EvalResult:
    """BOP 19 scores of one results file on one dataset split.

    Attributes:
        ar: mean of the three average recalls.
        ar_vsd, ar_mssd, ar_mspd: average recall of each error.
        time_per_image: mean seconds per image from the results, -1 when unknown.
        n_targets: GT instances to find.
        n_estimates: estimates evaluated (the top ``inst_count`` per image and target object).
        per_object: AR per obj_id.
    """

    ar: float
    ar_vsd: float
    ar_mssd: float
    ar_mspd: float
    time_per_image: float
    n_targets: int
    n_estimates: int
    per_object: dict[int, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, float | int]:
        """The JSON form: ar, ar_vsd, ar_mssd, ar_mspd, time_per_image, n_targets, n_estimates."""
        return {"ar": self.ar, "ar_vsd": self.ar_vsd, "ar_mssd": self.ar_mssd, "ar_mspd": self.ar_mspd,
                "time_per_image": self.time_per_image, "n_targets": self.n_targets, "n_estimates": self.n_estimates}


def time_per_image(rows: Sequence[ResultRow]) -> float:
    """Mean of the per-image times of ``rows``; -1 if any row's time is unknown (as BOP)."""
    times: dict[tuple[int, int], float] = {}
    for row in rows:
        if row.time < 0:
            return -1.0
        times.setdefault(row.key, row.time)
    return float(np.mean(list(times.values()))) if times else -1.0


def _ids(counts: Mapping[int, int]) -> str:
    shown = ", ".join(f"{k} ({n} row{'s' if n != 1 else ''})" for k, n in sorted(counts.items())[:5])
    return shown + (", ..." if len(counts) > 5 else "")


@dataclass(frozen=True)
class ResultsCheck:
    """What a results file covers of a split's targets, and what of it the evaluation ignores.

    Attributes:
        n_rows: rows in the file.
        unknown_objects: obj_id -> rows, for ids that are no object of the dataset.
        unknown_scenes: scene_id -> rows, for scenes the split does not have.
        rows_not_targets: rows of images of the split's scenes that are not target images.
        images_with_results: target images (of those evaluated) that have at least one row.
        images: target images evaluated (all, or the first ``--limit``).
    """

    n_rows: int
    unknown_objects: dict[int, int]
    unknown_scenes: dict[int, int]
    rows_not_targets: int
    images_with_results: int
    images: int
    est_distance: float = math.nan
    gt_distance: float = math.nan

    def errors(self) -> list[str]:
        """Problems that make the scores meaningless: no rows, another dataset's objects or scenes,
        translations in another unit than the ground truth's millimetres."""
        out = []
        if self.n_rows == 0:
            out.append("no result rows: nothing to evaluate (an empty file would score AR 0)")
        unit = self.translation_unit()
        if unit is not None:
            out.append(unit)
        if self.unknown_objects:
            out.append(f"rows name objects the dataset does not have: obj_id {_ids(self.unknown_objects)}; "
                       "results of another dataset?")
        if self.unknown_scenes:
            out.append(f"rows name scenes the split does not have: scene_id {_ids(self.unknown_scenes)}; "
                       "results of another dataset or split?")
        return out

    def translation_unit(self) -> str | None:
        """What is wrong when the estimates' median distance from the camera is far from the ground truth's
        (the same images): t in metres scores AR 0 with no other sign."""
        if not (self.est_distance > 0 and self.gt_distance > 0):
            return None
        ratio = self.est_distance / self.gt_distance
        if 1 / 2 <= ratio <= 2:
            return None
        said = (f"the estimates' median distance from the camera is {self.est_distance:.4g} mm, the ground truth's "
                f"{self.gt_distance:.4g} mm in the same images")
        unit = likely_unit(1 / ratio)
        if unit is not None:
            return (f"{said}: t looks like it is in {unit[1]}; BOP's t (cam_t_m2c) is in millimetres, "
                    f"multiply it by {unit[0]:g}")
        if 1 / 50 <= ratio <= 50:
            return None  # far off, but not a unit: poor estimates are the evaluation's to score
        return f"{said}: t is not in millimetres, or the results are of other images"

    def warnings(self) -> list[str]:
        """What the scores depend on that the user may not expect."""
        out = []
        if self.rows_not_targets:
            out.append(f"{self.rows_not_targets} row{'s' if self.rows_not_targets != 1 else ''} of images that are "
                       "not test targets are ignored (they do not count in the time per image either)")
        missing = self.images - self.images_with_results
        if self.n_rows and missing > 0:
            out.append(f"the results cover {self.images_with_results} of {self.images} target images: the other "
                       f"{missing} count as misses (--limit N scores the first N, as `posekit run --limit N` ran)")
        return out


def check_results(split: BopSplit, rows: Sequence[ResultRow], object_ids: Collection[int],
                  keys: Collection[tuple[int, int]] | None = None) -> ResultsCheck:
    """Check ``rows`` against ``split``'s target images (those of ``keys`` when given) and objects."""
    target_keys = set(split.target_keys())
    evaluated = target_keys if keys is None else target_keys & set(keys)
    scenes = set(split.scene_ids)
    objects = set(object_ids)
    unknown_objects: dict[int, int] = {}
    unknown_scenes: dict[int, int] = {}
    not_targets = 0
    covered = set()
    est_distances = []
    for row in rows:
        if row.obj_id not in objects:
            unknown_objects[row.obj_id] = unknown_objects.get(row.obj_id, 0) + 1
        if row.scene_id not in scenes:
            unknown_scenes[row.scene_id] = unknown_scenes.get(row.scene_id, 0) + 1
        elif row.key not in target_keys:
            not_targets += 1
        elif row.key in evaluated:
            covered.add(row.key)
            est_distances.append(float(np.linalg.norm(row.t)))
    gt_distances = [float(np.linalg.norm(g.pose.t)) for key in sorted(covered) for g in split.gt(*key)]
    median = lambda v: float(np.median(v)) if v else math.nan
    return ResultsCheck(len(rows), unknown_objects, unknown_scenes, not_targets, len(covered), len(evaluated),
                        median(est_distances), median(gt_distances))


def _visible(inst: GtInstance) -> bool:
    return inst.visib_fract < 0 or inst.visib_fract >= MIN_VISIB_FRACT


def _valid_mask(gts: Sequence[GtInstance], inst_count: int) -> np.ndarray:
    """(G,) the targets among one object's GT instances: the ``inst_count`` most visible of those >= 10 %."""
    order = sorted(range(len(gts)), key=lambda i: gts[i].visib_fract, reverse=True)
    valid = np.zeros(len(gts), bool)
    chosen = [i for i in order if _visible(gts[i])][:inst_count]
    valid[chosen] = True
    return valid


def _top_estimates(rows: Sequence[ResultRow], k: int) -> list[ResultRow]:
    """The ``k`` highest-scoring rows, ties in file order (Python's stable sort, as bop_toolkit)."""
    return sorted(rows, key=lambda r: r.score, reverse=True)[:k]


@dataclass
class _Context:
    models: Mapping[int, ObjectModel]
    vsd: VsdRenderer
    delta: float


def _image_object_errors(ctx: _Context, obj_id: int, ests: Sequence[ResultRow], gts: Sequence[GtInstance],
                         valid: np.ndarray, camera) -> dict[str, np.ndarray]:
    """Normalised errors (E, G, M) of one image's estimates of one object against its GT.

    VSD is left at 1 against GT instances that are no targets (never matched: no render needed).
    """
    model = ctx.models[obj_id]
    verts = model.mesh.vertices.astype(np.float64)
    R_e = np.stack([r.R for r in ests])
    t_e = np.stack([r.t for r in ests])
    R_g = np.stack([g.pose.R for g in gts])
    t_g = np.stack([g.pose.t for g in gts])
    # Errors at or above the largest threshold never match: let the error functions prune there.
    mssd_cap = MSSD_THRESHOLDS.max() * model.diameter
    mspd_cap = MSPD_THRESHOLDS.max() * camera.width / 640.0
    mssd = mssd_matrix(R_e, t_e, R_g, t_g, verts, model.symmetries, cap=mssd_cap) / model.diameter
    mspd = mspd_matrix(R_e, t_e, R_g, t_g, verts, model.symmetries, camera, cap=mspd_cap) * (640.0 / camera.width)
    taus_mm = VSD_TAUS * model.diameter
    vsd = np.ones((len(ests), len(gts), len(taus_mm)))
    for e, row in enumerate(ests):
        est_pose = _pose_of(row)
        for g, inst in enumerate(gts):
            if est_pose is None or not valid[g]:
                continue
            vsd[e, g] = ctx.vsd.errors(obj_id, est_pose, ("est", e, obj_id), inst.pose, ("gt", inst.gt_index),
                                       ctx.delta, taus_mm)
    return {"vsd": vsd, "mssd": mssd[:, :, None], "mspd": mspd[:, :, None]}


def _pose_of(row: ResultRow) -> Pose | None:
    try:
        return Pose(row.R, row.t)
    except ValueError:  # not a rotation within tolerance: nothing to render
        return None


def evaluate_rows(
    split: BopSplit,
    rows: Sequence[ResultRow],
    models: Mapping[int, ObjectModel],
    *,
    delta: float = 15.0,
    progress: bool = True,
    keys: Collection[tuple[int, int]] | None = None,
) -> tuple[RecallCounter, int]:
    """Match ``rows`` against the split's targets: (recall counter, number of estimates evaluated).

    ``keys`` restricts the evaluation to those (scene_id, im_id) images.
    """
    from threadpoolctl import threadpool_limits
    from tqdm import tqdm

    by_key: dict[tuple[int, int, int], list[ResultRow]] = {}
    for row in rows:
        by_key.setdefault((row.scene_id, row.im_id, row.obj_id), []).append(row)
    targets: dict[tuple[int, int], dict[int, int]] = {}
    wanted = None if keys is None else set(keys)
    for t in split.targets():
        if wanted is None or (t.scene_id, t.im_id) in wanted:
            targets.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    missing = sorted({o for objs in targets.values() for o in objs} - set(models))
    if missing:
        raise DatasetError(f"{split.dataset.root}: targets name objects {missing} that have no evaluation model")
    counter, n_est = RecallCounter(), 0
    ctx = _Context(models, VsdRenderer(models), delta)
    # The error matrices are many small products (inner size 3 or 10): threads only add overhead.
    with threadpool_limits(1, user_api="blas"):
        for key in tqdm(sorted(targets), desc=f"eval {split.dataset.name}/{split.name}", unit="img",
                        disable=not progress):
            n_est += _evaluate_image(split, key, targets[key], by_key, ctx, counter)
    return counter, n_est


def _evaluate_image(split: BopSplit, key: tuple[int, int], targets: Mapping[int, int],
                    by_key: Mapping[tuple[int, int, int], list[ResultRow]], ctx: _Context,
                    counter: RecallCounter) -> int:
    """Match one image's estimates; returns the number of estimates evaluated."""
    frame, n_est = None, 0
    all_gt = split.gt(*key)
    for obj_id, inst_count in sorted(targets.items()):
        gts = [g for g in all_gt if g.obj_id == obj_id]
        valid = _valid_mask(gts, inst_count)
        if not valid.any():
            continue
        # inst_count of BOP's targets files equals the valid count; targets derived from all GT may be more.
        ests = _top_estimates(by_key.get((*key, obj_id), []), int(valid.sum()))
        n_est += len(ests)
        if not ests:
            counter.add(obj_id, {k.name: np.zeros((0, len(gts), 1)) for k in counter.kinds}, valid)
            continue
        if frame is None:
            frame = split.frame(*key)
            ctx.vsd.new_image(frame.depth, frame.camera)
        counter.add(obj_id, _image_object_errors(ctx, obj_id, ests, gts, valid, frame.camera), valid)
    return n_est


def evaluate(dataset: BopDataset, split: str, rows: Sequence[ResultRow], *, progress: bool = True,
             keys: Collection[tuple[int, int]] | None = None) -> EvalResult:
    """BOP 19 scores of ``rows`` on ``dataset``'s ``split`` (uses ``dataset.models_eval()``).

    ``keys`` evaluates only those (scene_id, im_id) images (e.g. a run with ``--limit``).
    The time per image is the mean over the evaluated target images that have rows:
    rows of other images (not targets, or left out by ``keys``) do not change it.

    Raises:
        DatasetError: the split has no targets (no GT), or a target object has no model.
    """
    sp = dataset.split(split)
    evaluated = set(sp.target_keys()) if keys is None else set(sp.target_keys()) & set(keys)
    counter, n_est = evaluate_rows(sp, rows, dataset.models_eval(), delta=vsd_delta(dataset.name), progress=progress,
                                   keys=keys)
    if counter.n_targets == 0:
        raise DatasetError(f"{sp.path}: no targets to evaluate (no ground truth at least 10 % visible)")
    if rows and n_est == 0:
        warnings.warn(f"no result row matches a target image and object of {sp.path}: wrong dataset or split?",
                      RuntimeWarning, stacklevel=2)
    ars = counter.average_recalls()
    per_object = {obj: float(np.mean(list(counter.average_recalls(obj).values())))
                  for obj in sorted(counter.targets) if counter.targets[obj] > 0}
    return EvalResult(
        ar=float(np.mean([ars["vsd"], ars["mssd"], ars["mspd"]])),
        ar_vsd=ars["vsd"], ar_mssd=ars["mssd"], ar_mspd=ars["mspd"],
        time_per_image=time_per_image([r for r in rows if r.key in evaluated]),
        n_targets=counter.n_targets, n_estimates=n_est, per_object=per_object,
    )


def core_average(results: Mapping[str, EvalResult]) -> EvalResult:
    """The BOP core average over datasets: each AR and the time averaged over datasets.

    Counts are summed; the time is -1 when any dataset's is unknown; ``per_object`` is empty
    (object ids are per dataset).
    """
    if not results:
        raise ValueError("core_average needs at least one dataset's result")
    vals = list(results.values())
    times = [r.time_per_image for r in vals]
    mean = lambda name: float(np.mean([getattr(r, name) for r in vals]))
    return EvalResult(
        ar=mean("ar"), ar_vsd=mean("ar_vsd"), ar_mssd=mean("ar_mssd"), ar_mspd=mean("ar_mspd"),
        time_per_image=-1.0 if any(t < 0 or math.isnan(t) for t in times) else float(np.mean(times)),
        n_targets=sum(r.n_targets for r in vals), n_estimates=sum(r.n_estimates for r in vals),
    )
