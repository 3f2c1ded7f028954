"""Contract tests for plugin authors, and small synthetic inputs to run them on.

Subclass a contract in your own test module and override its fixtures::

    from posekit.testing import DetectorContract

    class TestMyDetector(DetectorContract):
        @pytest.fixture
        def detector(self):
            return MyDetector(threshold=0.5)

pytest then runs every ``test_*`` method of the contract against your plugin.
Each contract checks the form of the output that the rest of posekit relies
on, not its accuracy. This module imports pytest; import it from tests only.
"""
from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence

import numpy as np
import pytest

from .interfaces import Detector, PoseEstimator, Verifier
from .types import CameraIntrinsics, Detection, Frame, Mesh, ObjectModel, Pose, PoseHypothesis

__all__ = [
    "DetectorContract",
    "PoseEstimatorContract",
    "VerifierContract",
    "box_model",
    "box_scene_frame",
    "assert_proper_rotation",
]

CAMERA = CameraIntrinsics(fx=572.4, fy=573.6, cx=159.5, cy=119.5, width=320, height=240)


def box_model(obj_id: int = 1, size: tuple[float, float, float] = (60.0, 40.0, 30.0)) -> ObjectModel:
    """A box of ``size`` mm centred at the origin, 12 triangles, with a colour per face pair."""
    sx, sy, sz = (s / 2.0 for s in size)
    corners = np.array(
        [[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], dtype=np.float32
    )
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        dtype=np.int32,
    )
    colors = (corners - corners.min(0)) / np.ptp(corners, axis=0) * 200 + 30
    diameter = float(2 * np.linalg.norm([sx, sy, sz]))
    return ObjectModel(obj_id, Mesh(corners, faces, vertex_colors=colors.astype(np.uint8)), diameter)


def box_scene_frame(
    pose: Pose | None = None,
    size: tuple[float, float, float] = (60.0, 40.0, 30.0),
    camera: CameraIntrinsics = CAMERA,
    table_mm: float = 700.0,
) -> tuple[Frame, np.ndarray]:
    """A frame of one axis-aligned box in front of a flat background, and its visible mask.

    Rendered analytically (no renderer needed): the box's front face is the
    nearest surface, ``z = t_z - size_z / 2``; the rest of the image is a
    fronto-parallel plane at ``table_mm``. Only rotations about the optical axis
    by multiples of 90 degrees keep this exact; the default pose is the identity
    rotation at (0, 0, 500) mm.
    """
    pose = pose or Pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
    h, w = camera.height, camera.width
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    half = np.abs(pose.R @ (np.asarray(size) / 2.0))
    z_front = pose.t[2] - half[2]
    x = (u - camera.cx) / camera.fx * z_front
    y = (v - camera.cy) / camera.fy * z_front
    mask = (np.abs(x - pose.t[0]) <= half[0]) & (np.abs(y - pose.t[1]) <= half[1])
    depth = np.where(mask, z_front, table_mm).astype(np.float32)
    rgb = np.full((h, w, 3), 90, np.uint8)
    rgb[mask] = (200, 60, 40)
    return Frame(0, 0, camera, rgb, depth), mask


def assert_proper_rotation(R: np.ndarray, tol: float = 1e-6) -> None:
    """Assert ``R`` is orthonormal to ``tol`` with determinant +1."""
    R = np.asarray(R, dtype=np.float64)
    assert R.shape == (3, 3)
    assert np.abs(R.T @ R - np.eye(3)).max() < tol, f"R is not orthonormal: {R}"
    assert abs(np.linalg.det(R) - 1.0) < tol, f"det R = {np.linalg.det(R)}"


def _digest(frame: Frame) -> str:
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(frame.rgb).tobytes())
    h.update(np.ascontiguousarray(frame.depth).tobytes())
    return h.hexdigest()


class DetectorContract:
    """What every Detector must do. Override ``detector``; optionally ``frames``, ``object_ids``."""

    @pytest.fixture
    def detector(self) -> Detector:
        raise NotImplementedError("override the 'detector' fixture to return your Detector")

    @pytest.fixture
    def frames(self) -> list[Frame]:
        return [box_scene_frame()[0]]

    @pytest.fixture
    def object_ids(self) -> set[int]:
        """The object ids the detector may return."""
        return {1}

    def test_is_a_named_detector(self, detector: Detector) -> None:
        assert isinstance(detector, Detector)
        assert detector.name and detector.kind == "detector"

    def test_returns_detections(self, detector: Detector, frames: list[Frame]) -> None:
        for frame in frames:
            out = detector.detect(frame)
            assert isinstance(out, list)
            assert all(isinstance(d, Detection) for d in out)

    def test_masks_have_frame_size(self, detector: Detector, frames: list[Frame]) -> None:
        for frame in frames:
            for det in detector.detect(frame):
                assert det.mask.shape == frame.depth.shape
                assert det.mask.dtype == bool

    def test_scores_in_unit_interval(self, detector: Detector, frames: list[Frame]) -> None:
        for frame in frames:
            for det in detector.detect(frame):
                assert 0.0 <= det.score <= 1.0

    def test_boxes_inside_image(self, detector: Detector, frames: list[Frame]) -> None:
        for frame in frames:
            for det in detector.detect(frame):
                x, y, w, h = det.bbox_xywh
                assert x >= 0 and y >= 0
                assert x + w <= frame.camera.width + 1e-6 and y + h <= frame.camera.height + 1e-6

    def test_known_object_ids(self, detector: Detector, frames: list[Frame], object_ids: set[int]) -> None:
        for frame in frames:
            for det in detector.detect(frame):
                assert det.obj_id in object_ids

    def test_frame_not_mutated(self, detector: Detector, frames: list[Frame]) -> None:
        for frame in frames:
            before = _digest(frame)
            detector.detect(frame)
            assert _digest(frame) == before

    def test_deterministic(self, detector: Detector, frames: list[Frame]) -> None:
        frame = frames[0]
        a, b = detector.detect(frame), detector.detect(frame)
        assert [(d.obj_id, round(d.score, 5)) for d in a] == [(d.obj_id, round(d.score, 5)) for d in b]

    def test_blank_frame(self, detector: Detector, frames: list[Frame]) -> None:
        cam = frames[0].camera
        blank = Frame(0, 0, cam, np.zeros((cam.height, cam.width, 3), np.uint8),
                      np.zeros((cam.height, cam.width), np.float32))
        assert isinstance(detector.detect(blank), list)


class PoseEstimatorContract:
    """What every PoseEstimator must do. Override ``estimator``; optionally the scene fixtures."""

    @pytest.fixture
    def estimator(self) -> PoseEstimator:
        raise NotImplementedError("override the 'estimator' fixture to return your PoseEstimator")

    @pytest.fixture
    def scene(self) -> tuple[Frame, list[Detection], dict[int, ObjectModel]]:
        frame, mask = box_scene_frame()
        model = box_model(1)
        return frame, [Detection.from_mask(1, 1.0, mask)], {1: model}

    def _check(self, hyps: Sequence[PoseHypothesis], models: Mapping[int, ObjectModel]) -> None:
        assert isinstance(hyps, list)
        for h in hyps:
            assert isinstance(h, PoseHypothesis)
            assert h.obj_id in models
            assert_proper_rotation(h.pose.R)
            assert np.isfinite(h.pose.t).all()
            assert 0.0 <= h.score <= 1.0

    def test_is_a_named_estimator(self, estimator: PoseEstimator) -> None:
        assert isinstance(estimator, PoseEstimator)
        assert estimator.name and estimator.kind == "pose"

    def test_with_detections(self, estimator: PoseEstimator, scene) -> None:
        frame, dets, models = scene
        hyps = estimator.estimate(frame, dets, models)
        self._check(hyps, models)
        for h in hyps:
            assert h.detection is not None and any(h.detection is d for d in dets)
            assert h.obj_id == h.detection.obj_id

    def test_full_scene(self, estimator: PoseEstimator, scene) -> None:
        frame, _, models = scene
        self._check(estimator.estimate(frame, None, models), models)

    def test_no_detections_no_hypotheses(self, estimator: PoseEstimator, scene) -> None:
        frame, _, models = scene
        assert estimator.estimate(frame, [], models) == []

    def test_frame_not_mutated(self, estimator: PoseEstimator, scene) -> None:
        frame, dets, models = scene
        before = _digest(frame)
        estimator.estimate(frame, dets, models)
        assert _digest(frame) == before


class VerifierContract:
    """What every Verifier must do. Override ``verifier``; optionally ``case``."""

    @pytest.fixture
    def verifier(self) -> Verifier:
        raise NotImplementedError("override the 'verifier' fixture to return your Verifier")

    @pytest.fixture
    def case(self) -> tuple[Frame, list[PoseHypothesis], dict[int, ObjectModel]]:
        frame, mask = box_scene_frame()
        model = box_model(1)
        pose = Pose(np.eye(3), np.array([0.0, 0.0, 500.0]))
        hyp = PoseHypothesis(1, pose, 0.9, Detection.from_mask(1, 1.0, mask))
        return frame, [hyp], {1: model}

    def test_is_a_named_verifier(self, verifier: Verifier) -> None:
        assert isinstance(verifier, Verifier)
        assert verifier.name and verifier.kind == "verifier"

    def test_one_output_per_input(self, verifier: Verifier, case) -> None:
        frame, hyps, models = case
        out = verifier.verify(frame, hyps, models)
        assert len(out) == len(hyps)
        for a, b in zip(hyps, out):
            assert a.obj_id == b.obj_id
            assert b.detection is a.detection
            assert_proper_rotation(b.pose.R)
            assert 0.0 <= b.score <= 1.0

    def test_asymmetric_objects_unchanged(self, verifier: Verifier, case) -> None:
        frame, hyps, models = case
        out = verifier.verify(frame, hyps, models)
        for a, b in zip(hyps, out):
            sym = models[a.obj_id].geometric_symmetries
            if sym is None or len(sym) == 1:
                np.testing.assert_allclose(b.pose.matrix, a.pose.matrix, atol=1e-9)

    def test_empty_input(self, verifier: Verifier, case) -> None:
        frame, _, models = case
        assert verifier.verify(frame, [], models) == []
