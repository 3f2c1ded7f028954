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

A detector that ``posekit train-detector`` can train carries a :class:`Trainable`
capability on its record: the network's architecture as a ``"module:attr"`` (a
:class:`posekit.training.models.Architecture`, imported only when a network is
built), the FPN levels it can build and the relative cost of a training epoch::

    trainable=posekit.Trainable("my_package.model:ARCHITECTURE", levels=(3, 6), epoch_cost=0.6)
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


def _check_factory(owner: str, what: str, value: str) -> None:
    module, sep, attr = value.partition(":")
    if not (module and sep and attr):
        raise ValueError(f"{owner}: {what} must be 'module:attr', got {value!r}")


@dataclass(frozen=True)
class Trainable:
    """The training capability of a detector plugin: what ``posekit.training`` needs, as data.

    Attributes:
        architecture: ``"module:attr"`` of the network's
            :class:`~posekit.training.models.Architecture` (its builder and export head),
            imported only when a network is built or exported.
        levels: the lowest and highest FPN level P_l (stride 2**l px) the network can build;
            the lowest must come from the backbone body (2 to 5). Training picks the levels
            it uses within this range from the object sizes.
        epoch_cost: time of one training epoch relative to Mask R-CNN's (1.0) at the same
            setting; the selector starts the costliest trainings first.
        backbones: the backbones the architecture builds itself (the first is its default);
            empty: any of posekit's (:mod:`posekit.training.backbones`).
    """

    architecture: str
    levels: tuple[int, int] = (2, 6)
    epoch_cost: float = 1.0
    backbones: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _check_factory("trainable detector", "architecture", self.architecture)
        lo, hi = (int(v) for v in self.levels)
        if not 2 <= lo <= 5 or hi < lo:
            raise ValueError(f"trainable detector {self.architecture!r}: levels must be (lowest, highest) with "
                             f"2 <= lowest <= 5 and highest >= lowest, got {self.levels!r}")
        if not self.epoch_cost > 0:
            raise ValueError(f"trainable detector {self.architecture!r}: epoch_cost must be > 0, "
                             f"got {self.epoch_cost!r}")
        object.__setattr__(self, "levels", (lo, hi))
        object.__setattr__(self, "backbones", tuple(self.backbones))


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
        trainable: a detector's training capability (``posekit train-detector`` and
            ``posekit select`` train it), or None.
        selectable: whether ``posekit select`` may consider it as a candidate (False for a
            plugin that reads the ground truth, such as ``oracle``).
    """

    name: str
    kind: str
    factory: str
    summary: str = ""
    defaults: Mapping[str, Any] = field(default_factory=dict)
    distribution: str = ""
    params: ParamSpec | None = None
    trainable: Trainable | None = None
    selectable: bool = True

    def __post_init__(self) -> None:
        if self.kind not in PLUGIN_KINDS:
            raise ValueError(f"plugin {self.name!r}: kind must be one of {PLUGIN_KINDS}, got {self.kind!r}")
        if not self.name or any(c.isspace() for c in self.name):
            raise ValueError(f"plugin name must be a non-empty word, got {self.name!r}")
        _check_factory(f"plugin {self.name!r}", "factory", self.factory)
        if self.trainable is not None and (self.kind != "detector" or not isinstance(self.trainable, Trainable)):
            raise ValueError(f"plugin {self.name!r}: only a detector can be trainable, with a posekit.Trainable; "
                             f"got kind {self.kind!r}, {self.trainable!r}")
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
