"""Hook specifications and the records plugins register.

A plugin distribution declares one entry point in the ``posekit`` group that
names a module (or object) with a ``posekit_plugins`` hook implementation::

    import posekit

    @posekit.hookimpl
    def posekit_plugins():
        yield posekit.PluginRecord(
            name="my-detector",
            kind="detector",
            factory="my_package.detector:MyDetector",
            summary="What it does, in one line",
            params=posekit.ParamSpec(
                posekit.Param("threshold", 0.5, "detections scoring lower are dropped", min=0, max=1),
            ),
        )

Records are data: listing plugins never imports their factories (nor torch).
``params`` is the typed declaration (:mod:`posekit.params`) that ``--param``
values are parsed and checked against; a record may give bare ``defaults``
instead, whose types are then taken from the default values.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import pluggy

from .params import ParamSpec

PROJECT = "posekit"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)

#: The plugin kinds, in the order of the pipeline.
PLUGIN_KINDS = ("detector", "pose", "verifier")


@dataclass(frozen=True)
class PluginRecord:
    """One registered plugin.

    Attributes:
        name: unique within its kind, e.g. ``"maskrcnn"``.
        kind: ``"detector"``, ``"pose"`` or ``"verifier"``.
        factory: ``"module:attr"`` of the plugin class, imported on first use.
        summary: one line for ``posekit plugins``.
        defaults: the parameters the plugin accepts, with their default values
            (derived from ``params`` when that is given).
        params: the typed declaration of the parameters; inferred from ``defaults`` when not given.
        distribution: the package that registered it (filled in by the manager).
    """

    name: str
    kind: str
    factory: str
    summary: str = ""
    defaults: Mapping[str, Any] = field(default_factory=dict)
    distribution: str = ""
    params: ParamSpec | None = None

    def __post_init__(self) -> None:
        if self.kind not in PLUGIN_KINDS:
            raise ValueError(f"plugin {self.name!r}: kind must be one of {PLUGIN_KINDS}, got {self.kind!r}")
        if not self.name or any(c.isspace() for c in self.name):
            raise ValueError(f"plugin name must be a non-empty word, got {self.name!r}")
        module, sep, attr = self.factory.partition(":")
        if not (module and sep and attr):
            raise ValueError(f"plugin {self.name!r}: factory must be 'module:attr', got {self.factory!r}")
        if self.params is None:
            object.__setattr__(self, "params", ParamSpec.infer(self.defaults))
        elif not isinstance(self.params, ParamSpec):
            raise ValueError(f"plugin {self.name!r}: params must be a posekit.ParamSpec, got {self.params!r}")
        elif self.defaults and dict(self.defaults) != self.params.defaults:
            raise ValueError(f"plugin {self.name!r}: give params or defaults, not both")
        object.__setattr__(self, "defaults", MappingProxyType(self.params.defaults))


class PosekitSpecs:
    """The hooks a posekit plugin module may implement."""

    @hookspec
    def posekit_plugins(self) -> Iterable[PluginRecord]:  # type: ignore[empty-body]
        """Yield the :class:`PluginRecord` of every plugin this module provides."""
