"""How fast the featurepoint verifier resolves symmetric poses, with and without its keypoint database.

Run with ``make bench``. On the test images of a synthetic ycbv-like split
(textured cans and boxes on a table, 640x480), every instance of an object
whose texture breaks its shape's symmetries gets one hypothesis at a wrong
symmetric pose (its true pose times a random one of its symmetries) with its
true visible mask. The verifier must turn each back. Printed, per setting
(``views`` 0: render ~30 symmetric poses per hypothesis; 48: rank them by the
database and render the best (``shortlist`` 1, the default, or the 2 best) and the
input; ``climb``: then the best one's neighbours): seconds per hypothesis and per stage, the setup time per object
(the database's build for the first database setting; later ones load it
from the disk cache), and how many hypotheses come back within 10 degrees
of the truth (modulo the evaluation's
symmetries). Timings are wall-clock seconds of this process on one thread; on
a shared machine they are only comparable within one run.
"""
import time
from collections import Counter

import numpy as np
import pytest

from posekit.datasets import BopDataset
from posekit.plugins.verifiers.featurepoint import FeaturePointVerifier
from posekit.types import Detection, Pose, PoseHypothesis

pytestmark = pytest.mark.usefixtures("private_cache")

IMAGES = 4
SETTINGS = {"renders (views 0)": {"views": 0}, "database (views 48)": {"views": 48},
            "database, shortlist 2": {"views": 48, "shortlist": 2}, "database + climb": {"views": 48, "climb": True}}


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    from posekit.synth import SplitSize, generate

    root = tmp_path_factory.mktemp("bench-verifier") / "ycbv-like"
    generate("ycbv-like", root, seed=1, sizes={"test": SplitSize(1, IMAGES)}, progress=False)
    return BopDataset(root).split("test")


def _angle_mod(R: np.ndarray, truth: np.ndarray, symmetries: np.ndarray) -> float:
    """Smallest rotation angle (degrees) between R and truth @ S over the evaluation's symmetries S."""
    c = (np.einsum("ij,kij->k", R, truth[None] @ symmetries[:, :3, :3]) - 1.0) / 2.0  # trace(R^T truth S)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))).min())


def _wrong_hypotheses(split, verifier: FeaturePointVerifier, seed: int = 0):
    """Per image: (frame, hypotheses at wrong symmetric poses, their true poses, models)."""
    rng = np.random.default_rng(seed)
    models = split.models
    out = []
    for key in split.image_keys()[:IMAGES]:
        frame = split.frame(*key)
        hyps, truths = [], []
        for gt in split.gt(*key):
            model = models[gt.obj_id]
            cands = verifier._prep(model).candidates
            mask = split.mask(*key, gt.gt_index)
            if cands is None or mask.sum() < 400:
                continue
            S = cands.transforms[int(rng.integers(1, len(cands.transforms)))]
            det = Detection.from_mask(gt.obj_id, 1.0, mask)
            hyps.append(PoseHypothesis(gt.obj_id, Pose.from_matrix(gt.pose.matrix @ S), 1.0, det))
            truths.append(gt.pose)
        out.append((frame, hyps, truths))
    return out, models


def test_featurepoint_renders_against_database(benchmark, split):
    rows = []

    def run():
        rows.clear()
        for label, params in SETTINGS.items():
            verifier = FeaturePointVerifier(threads=1, **params)
            t0 = time.perf_counter()
            verifier.setup(split)
            prep = time.perf_counter() - t0
            frames, models = _wrong_hypotheses(split, verifier)
            n, right, seconds = 0, 0, 0.0
            for frame, hyps, truths in frames:
                t0 = time.perf_counter()
                outs = verifier.verify(frame, hyps, models)
                seconds += time.perf_counter() - t0
                for out, truth in zip(outs, truths):
                    n += 1
                    right += _angle_mod(out.pose.R, truth.R, models[out.obj_id].symmetries) <= 10.0
            stages = Counter({k: v for k, v in verifier.timings.items() if k != "prep"})
            resolved = sum(1 for o in verifier._objects.values() if o.candidates is not None)
            rows.append((label, n, right, seconds / max(n, 1), {k: v / max(n, 1) for k, v in stages.items()},
                         prep / max(resolved, 1)))

    benchmark.pedantic(run, rounds=1, iterations=1)
    print()
    print(f"{'setting':22s} {'hyps':>4s} {'right':>5s} {'s/hyp':>6s}  per stage (s/hyp)          prep s/object")
    for label, n, right, per, stages, prep in rows:
        st = ", ".join(f"{k} {v:.3f}" for k, v in sorted(stages.items()))
        print(f"{label:22s} {n:4d} {right:5d} {per:6.3f}  {st:26s} {prep:.2f}")
    benchmark.extra_info["table"] = [dict(setting=r[0], hypotheses=r[1], right=r[2], seconds_per_hypothesis=r[3],
                                          stages=r[4], prep_seconds_per_object=r[5]) for r in rows]
    assert rows[0][1] > 0 and rows[0][1] == rows[1][1]
