"""Helpers shared by the run, executor and CLI tests: fake plugins whose rows are known exactly.

``install_fakes`` registers, through a real entry point, ``faulty`` (a detector
returning the split's GT visible masks, with one fault injected on one image)
and ``counting`` (a pose estimator that turns each detection into a pose
computed from the image and object ids, and logs its calls and the frame's
instance counts); ``expected_rows``
gives the rows they produce. The rest runs them (or PPF, ``PPF``) through an
executor and compares results files.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from posekit.datasets import BopDataset
from posekit.pipeline import Pipeline
from posekit.registry import Combination
from posekit.results import read_results
from posekit.runner import run_split

from tests.conftest import write_dist

REGISTRATION = '''
import posekit

@posekit.hookimpl
def posekit_plugins():
    yield posekit.PluginRecord(name="faulty", kind="detector", factory="fake_impl:FaultyDetector",
                               summary="test: GT masks with one injected fault",
                               defaults={"fault": "none", "bad_im": -1})
    yield posekit.PluginRecord(name="counting", kind="pose", factory="fake_impl:CountingPose",
                               summary="test: poses from ids, logs its calls",
                               defaults={"log": "", "crash_im": -1, "crash_times": 1, "hang_im": -1,
                                         "fail_import": False})
'''

IMPL = '''
import os
import time

import numpy as np

from posekit.interfaces import Detector, PoseEstimator
from posekit.types import Detection, Pose, PoseHypothesis


class FaultyDetector(Detector):
    name = "faulty"

    def setup(self, split):
        self.split = split

    def detect(self, frame):
        out = []
        for gt in self.split.gt(frame.scene_id, frame.im_id):
            mask = self.split.mask(frame.scene_id, frame.im_id, gt.gt_index)
            if mask.any():
                out.append(Detection.from_mask(gt.obj_id, 0.9, mask))
        if frame.im_id != self.params["bad_im"]:
            return out
        fault, first = self.params["fault"], out[0]
        if fault == "raise":
            raise RuntimeError("simulated detector failure")
        if fault == "wrong_size":
            out[0] = Detection.from_mask(first.obj_id, 0.9, first.mask[::2, ::2])
        elif fault == "unknown_obj":
            out[0] = Detection(999, 0.9, first.mask, first.bbox_xywh)
        elif fault == "empty_mask":
            out[0] = Detection(first.obj_id, 0.9, np.zeros_like(first.mask), (0.0, 0.0, 0.0, 0.0))
        elif fault == "not_a_list":
            return {"obj": 1}
        return out


class CountingPose(PoseEstimator):
    name = "counting"

    def __init__(self, **params):
        super().__init__(**params)
        self.table = None

    def _log(self, text):
        if self.params["log"]:
            with open(self.params["log"], "a") as fh:
                fh.write(f"{text} {os.getpid()}\\n")

    def setup(self, split):
        if self.table is None:
            self.table = {o: float(m.diameter) for o, m in split.models.items()}
            self._log("built")
        self._log("setup")

    def export_state(self):
        return self.table

    def import_state(self, state):
        if self.params["fail_import"]:
            raise RuntimeError("cannot install the shipped table")
        self.table = dict(state)

    def estimate(self, frame, detections, models):
        self._log(f"estimate {frame.scene_id} {frame.im_id}")
        counts = ",".join(f"{o}:{n}" for o, n in sorted(frame.instances.items())) or "-"
        self._log(f"instances {frame.scene_id} {frame.im_id} {counts}")
        if frame.im_id == self.params["crash_im"]:
            marker = self.params["log"] + f".crash{frame.im_id}"
            done = len(open(marker).read()) if os.path.exists(marker) else 0
            if done < self.params["crash_times"]:
                with open(marker, "a") as fh:
                    fh.write("x")
                os._exit(3)
        if frame.im_id == self.params["hang_im"]:  # the first try hangs until killed from outside
            marker = self.params["log"] + f".hang{frame.im_id}"
            if not os.path.exists(marker):
                open(marker, "w").close()
                time.sleep(120)
        out = []
        for d in detections:
            t = np.array([float(frame.im_id), float(d.obj_id), self.table[d.obj_id]])
            out.append(PoseHypothesis(d.obj_id, Pose(np.eye(3), t), 0.5 * d.score, d))
        return out
'''


def install_fakes(site) -> None:
    """Register the ``faulty`` detector and ``counting`` pose estimator under ``site``."""
    write_dist(site, "posekit-fakes", {"fakes": "fake_plugins"}, {"fake_plugins": REGISTRATION, "fake_impl": IMPL})


def empty_registry(folder) -> str:
    """An existing, empty registry file in ``folder`` (so that no ./registry.toml is read)."""
    path = folder / "empty-registry.toml"
    path.write_text("")
    return str(path)


def fake_combo(**detector) -> Combination:
    return Combination("faulty", "counting", "none", params={"detector": detector})


def expected_rows(split, keys, skip=(), drop=None):
    """Rows the fakes give, computed from the GT: (scene, im, obj, score, t) per visible instance."""
    diam = {o: m.diameter for o, m in split.models.items()}
    out = []
    for key in keys:
        if key in skip:
            continue
        insts = [g for g in split.gt(*key) if split.mask(*key, g.gt_index).any()]
        if drop is not None and key == drop:
            insts = insts[1:]
        out += [(key[0], key[1], g.obj_id, 0.45, [float(key[1]), float(g.obj_id), diam[g.obj_id]]) for g in insts]
    return out


def instances_seen(log):
    """The Frame.instances each ``counting`` estimate saw: {(scene, im): {obj_id: count}}."""
    out = {}
    for _, sid, im, counts, _pid in log_lines(log, "instances"):
        pairs = [] if counts == "-" else [c.split(":") for c in counts.split(",")]
        out[(int(sid), int(im))] = {int(o): int(n) for o, n in pairs}
    return out


def got_rows(path):
    return [(r.scene_id, r.im_id, r.obj_id, r.score, r.t.tolist()) for r in read_results(path)]


#: PPF on the oracle's masks, with few reference points and ICP iterations (quick, still real work).
PPF = Combination("oracle", "ppf-masked", "none", params={"pose": {"ref_stride": 8, "icp_iterations": 6}})


def counting(log, **pose) -> Combination:
    combo = fake_combo()
    return Combination(combo.detector, combo.pose, params={**combo.params, "pose": {"log": str(log), **pose}})


def log_lines(path, word):
    return [line.split() for line in path.read_text().splitlines() if line.startswith(word)]


def same_rows(a, b):
    """Rows equal but for time; poses to 1e-9 (the PPF stage is not bit-reproducible run to run)."""
    ra, rb = read_results(a), read_results(b)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in ra] == [(r.scene_id, r.im_id, r.obj_id) for r in rb]
    for x, y in zip(ra, rb):
        assert x.score == pytest.approx(y.score, abs=1e-9)
        assert np.allclose(x.R, y.R, atol=1e-9) and np.allclose(x.t, y.t, atol=1e-6)
    return len(ra)


def check_state_shipped_to_two_workers(root, executor, tmp_path):
    """Run the counting fakes with ``executor`` (2 workers); check state was built on the driver only.

    Returns the split and the logged estimates (scene, im, obj, pid) for further checks.
    """
    ds = BopDataset(root)
    split = ds.split("test")
    log = tmp_path / "calls.log"
    summary = run_split(ds, "test", Pipeline(counting(log)), tmp_path / "out.csv", progress=False,
                        executor=executor)
    assert got_rows(tmp_path / "out.csv") == expected_rows(split, split.target_keys())
    built, setups, estimates = (log_lines(log, w) for w in ("built", "setup", "estimate"))
    assert len(built) == 1 and built[0][1] == str(os.getpid())  # built on the driver only, then shipped
    assert len(setups) == 3 and len({s[1] for s in setups}) == 3  # driver + 2 workers, each its own process
    assert {e[3] for e in estimates} <= {s[1] for s in setups} - {str(os.getpid())}
    assert summary.n_images == 3
    # the frames the workers built carry the targets' instance counts
    want = {k: split.instance_counts(*k) for k in split.target_keys()}
    assert instances_seen(log) == want and all(want.values())
    return split, estimates
