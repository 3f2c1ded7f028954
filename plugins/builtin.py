"""Registration of posekit's built-in plugins.

This module is posekit's own ``posekit`` entry point: built-ins register
exactly as a third-party package would. Records are data only; the factories
(and torch, open3d, onnxruntime) are imported when a plugin is built. Each
trainable detector's package makes its own record (with its
:class:`~posekit.hookspecs.Trainable` capability); this hook yields it.
"""
from __future__ import annotations

from collections.abc import Iterator

from posekit.hookspecs import PluginRecord, hookimpl
from posekit.params import ParamSpec
from posekit.plugins.detectors import maskrcnn, retinamask
from posekit.plugins.detectors.oracle import ORACLE_PARAMS
from posekit.plugins.detectors.precomputed import PRECOMPUTED_PARAMS
from posekit.plugins.pose.ppf.defaults import PARAMS_FULL, PARAMS_MASKED
from posekit.plugins.verifiers.defaults import FEATUREPOINT_PARAMS


@hookimpl
def posekit_plugins() -> Iterator[PluginRecord]:
    yield PluginRecord(
        name="ppf-full",
        kind="pose",
        factory="posekit.plugins.pose.ppf.estimator:PPFFull",
        summary="baseline: point-pair-feature voting over the whole scene for every target object",
        params=PARAMS_FULL,
    )
    yield PluginRecord(
        name="ppf-masked",
        kind="pose",
        factory="posekit.plugins.pose.ppf.estimator:PPFMasked",
        summary="hybrid: point-pair-feature voting inside each detection's mask, for its object",
        params=PARAMS_MASKED,
    )
    yield PluginRecord(
        name="none",
        kind="verifier",
        factory="posekit.plugins.verifiers.none:NoVerifier",
        summary="no symmetry resolution: hypotheses pass unchanged",
        params=ParamSpec(),
    )
    yield PluginRecord(
        name="featurepoint",
        kind="verifier",
        factory="posekit.plugins.verifiers.featurepoint:FeaturePointVerifier",
        summary="symmetric shapes: renders each symmetric pose, keeps the one with most consistent feature matches",
        params=FEATUREPOINT_PARAMS,
    )
    yield PluginRecord(
        name="precomputed",
        kind="detector",
        factory="posekit.plugins.detectors.precomputed:PrecomputedDetector",
        summary="detections from a JSON file in BOP's default-detections format (COCO RLE)",
        params=PRECOMPUTED_PARAMS,
    )
    yield PluginRecord(
        name="oracle",
        kind="detector",
        factory="posekit.plugins.detectors.oracle:OracleDetector",
        summary="ground-truth visible masks of the split (measures the pose stage alone)",
        params=ORACLE_PARAMS,
        selectable=False,  # it reads the ground truth: never a candidate of `posekit select`
    )
    yield maskrcnn.record()
    yield retinamask.record()
