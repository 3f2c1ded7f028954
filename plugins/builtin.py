"""Registration of posekit's built-in plugins.

This module is posekit's own ``posekit`` entry point: built-ins register
exactly as a third-party package would. Records are data only; the factories
(and torch, open3d, onnxruntime) are imported when a plugin is built.
"""
from __future__ import annotations

from collections.abc import Iterator

from posekit.hookspecs import PluginRecord, hookimpl
from posekit.plugins.detectors._common import MASKRCNN_DEFAULTS, RETINAMASK_DEFAULTS
from posekit.plugins.pose.ppf.defaults import DEFAULTS_FULL, DEFAULTS_MASKED
from posekit.plugins.verifiers.defaults import FEATUREPOINT_DEFAULTS


@hookimpl
def posekit_plugins() -> Iterator[PluginRecord]:
    yield PluginRecord(
        name="ppf-full",
        kind="pose",
        factory="posekit.plugins.pose.ppf.estimator:PPFFull",
        summary="baseline: point-pair-feature voting over the whole scene for every target object",
        defaults=DEFAULTS_FULL,
    )
    yield PluginRecord(
        name="ppf-masked",
        kind="pose",
        factory="posekit.plugins.pose.ppf.estimator:PPFMasked",
        summary="hybrid: point-pair-feature voting inside each detection's mask, for its object",
        defaults=DEFAULTS_MASKED,
    )
    yield PluginRecord(
        name="none",
        kind="verifier",
        factory="posekit.plugins.verifiers.passthrough:PassThrough",
        summary="no symmetry resolution: hypotheses pass unchanged",
        defaults={},
    )
    yield PluginRecord(
        name="featurepoint",
        kind="verifier",
        factory="posekit.plugins.verifiers.featurepoint:FeaturePointResolver",
        summary="symmetric shapes: renders each symmetric pose, keeps the one with most consistent feature matches",
        defaults=FEATUREPOINT_DEFAULTS,
    )
    yield PluginRecord(
        name="precomputed",
        kind="detector",
        factory="posekit.plugins.detectors.precomputed:PrecomputedDetector",
        summary="detections from a JSON file in BOP's default-detections format (COCO RLE)",
        defaults={"path": "", "min_score": 0.0, "score_tolerance": 0.05},
    )
    yield PluginRecord(
        name="oracle",
        kind="detector",
        factory="posekit.plugins.detectors.oracle:OracleDetector",
        summary="ground-truth visible masks of the split (measures the pose stage alone)",
        defaults={"min_visib_fract": 0.0},
    )
    yield PluginRecord(
        name="maskrcnn",
        kind="detector",
        factory="posekit.plugins.detectors.maskrcnn:MaskRCNNDetector",
        summary="Mask R-CNN (torchvision, FPN) trained by `posekit train-detector`; ONNX Runtime or torch",
        defaults=MASKRCNN_DEFAULTS,
    )
    yield PluginRecord(
        name="retinamask",
        kind="detector",
        factory="posekit.plugins.detectors.retinamask:RetinaMaskDetector",
        summary="RetinaMask (RetinaNet + mask branch) trained by `posekit train-detector`; ONNX Runtime or torch",
        defaults=RETINAMASK_DEFAULTS,
    )
