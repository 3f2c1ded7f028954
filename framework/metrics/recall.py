"""Matching of estimates to GT poses and recall, as the BOP 19 evaluation does it.

Per image and object, the estimates (ranked by descending score) are matched
greedily: each takes the not yet matched *valid* GT instance with the lowest
error below the threshold (ties: the lower GT index). This is done for every
threshold (and for VSD every (tau, theta) pair) separately, all at once here.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["greedy_match", "ErrorKind", "RecallCounter", "BOP19_KINDS", "VSD_TAUS", "VSD_THETAS",
           "MSSD_THRESHOLDS", "MSPD_THRESHOLDS"]

#: VSD misalignment tolerances, fractions of the object diameter (bop_toolkit's np.arange).
VSD_TAUS = np.arange(0.05, 0.51, 0.05)
#: VSD correctness thresholds.
VSD_THETAS = np.arange(0.05, 0.51, 0.05)
#: MSSD correctness thresholds, fractions of the object diameter.
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
#: MSPD correctness thresholds in pixels, for errors normalised to a 640 px wide image.
MSPD_THRESHOLDS = np.arange(5, 51, 5).astype(np.float64)


def greedy_match(errors: np.ndarray, thresholds: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Greedy matching for many thresholds at once.

    Args:
        errors: (E, G, C) error of estimate e (rows in descending score) against GT g,
            for each of C criteria.
        thresholds: (C,) an error must be strictly below its threshold to match.
        valid: (G,) bool, the GT instances that may be matched (the targets).

    Returns:
        (G, C) bool: which GT instances are matched under each criterion.
    """
    errors = np.asarray(errors, dtype=np.float64)
    E, G, C = errors.shape
    thresholds = np.broadcast_to(np.asarray(thresholds, dtype=np.float64), (C,))
    matched = np.zeros((G, C), bool)
    cols = np.arange(C)
    allowed = np.asarray(valid, bool)[:, None]
    for e in range(E):  # sequential by nature: each estimate sees the earlier matches
        cand = allowed & ~matched & (errors[e] < thresholds)
        masked = np.where(cand, errors[e], np.inf)
        best = masked.argmin(axis=0)
        ok = cand[best, cols]
        matched[best[ok], cols[ok]] = True
    return matched


@dataclass(frozen=True)
class ErrorKind:
    """One error function's criteria: which error column and which threshold, per criterion."""

    name: str
    columns: np.ndarray  # (C,) index into the error's last axis
    thresholds: np.ndarray  # (C,) in the error's unit (fractions for the relative ones)


def _vsd_kind() -> ErrorKind:
    tau_idx, theta = np.meshgrid(np.arange(len(VSD_TAUS)), VSD_THETAS, indexing="ij")
    return ErrorKind("vsd", tau_idx.ravel(), theta.ravel())


#: The three BOP 19 errors: VSD over 10 x 10 (tau, theta) pairs, MSSD and MSPD over 10 thresholds.
BOP19_KINDS = (
    _vsd_kind(),
    ErrorKind("mssd", np.zeros(len(MSSD_THRESHOLDS), int), MSSD_THRESHOLDS),
    ErrorKind("mspd", np.zeros(len(MSPD_THRESHOLDS), int), MSPD_THRESHOLDS),
)


@dataclass
class RecallCounter:
    """True positives per object and criterion, and targets per object."""

    kinds: Sequence[ErrorKind] = BOP19_KINDS
    targets: dict[int, int] = field(default_factory=dict)
    hits: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)

    def add(self, obj_id: int, errors: dict[str, np.ndarray], valid: np.ndarray) -> None:
        """Match one image's estimates of one object.

        Args:
            obj_id: the object.
            errors: per kind name, (E, G, M) errors (already normalised: VSD as is,
                MSSD / diameter, MSPD * 640 / width), rows in descending score.
            valid: (G,) the GT instances that are targets.
        """
        valid = np.asarray(valid, bool)
        self.targets[obj_id] = self.targets.get(obj_id, 0) + int(valid.sum())
        per = self.hits.setdefault(obj_id, {k.name: np.zeros(len(k.thresholds), np.int64) for k in self.kinds})
        for kind in self.kinds:
            err = np.asarray(errors[kind.name], dtype=np.float64)
            if err.shape[0] == 0 or not valid.any():
                continue
            matched = greedy_match(err[:, :, kind.columns], kind.thresholds, valid)
            per[kind.name] += matched.sum(axis=0)

    @property
    def n_targets(self) -> int:
        return sum(self.targets.values())

    def recalls(self, obj_id: int | None = None) -> dict[str, np.ndarray]:
        """Per kind, (C,) recall per criterion: all objects' hits / targets, or one object's."""
        objs = list(self.targets) if obj_id is None else [obj_id]
        total = sum(self.targets[o] for o in objs)
        out = {}
        for kind in self.kinds:
            hits = sum((self.hits[o][kind.name] for o in objs if o in self.hits), np.zeros(len(kind.thresholds)))
            out[kind.name] = hits / total if total else np.zeros(len(kind.thresholds))
        return out

    def average_recalls(self, obj_id: int | None = None) -> dict[str, float]:
        """Per kind, the mean recall over its criteria (AR_VSD, AR_MSSD, AR_MSPD)."""
        return {name: float(r.mean()) for name, r in self.recalls(obj_id).items()}
