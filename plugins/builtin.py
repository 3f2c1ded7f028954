"""Registration of posekit's built-in plugins.

This module is posekit's own ``posekit`` entry point: built-ins register
exactly as a third-party package would. Records are data only; the factories
(and torch, open3d, onnxruntime) are imported when a plugin is built.
"""
from __future__ import annotations

from collections.abc import Iterator

from posekit.hookspecs import PluginRecord, hookimpl


@hookimpl
def posekit_plugins() -> Iterator[PluginRecord]:
    yield PluginRecord(
        name="none",
        kind="verifier",
        factory="posekit.plugins.verifiers.passthrough:PassThrough",
        summary="no symmetry resolution: hypotheses pass unchanged",
        defaults={},
    )
