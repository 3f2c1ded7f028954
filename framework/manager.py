"""Plugin discovery: entry points -> pluggy -> one flat table per kind.

Built-in plugins are registered through posekit's own ``posekit`` entry point,
exactly like third-party ones. ``POSEKIT_DISABLE_PLUGIN_AUTOLOAD=1`` loads only
posekit's own. A plugin module that fails to import is reported once (a
warning) and skipped; two plugins of one kind with the same name are an error
naming both distributions.
"""
from __future__ import annotations

import functools
import importlib
import importlib.metadata as md
import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import pluggy

from .errors import PluginError
from .hookspecs import PLUGIN_KINDS, PROJECT, PluginRecord, PosekitSpecs

ENTRY_POINT_GROUP = "posekit"
DISABLE_AUTOLOAD_ENV = "POSEKIT_DISABLE_PLUGIN_AUTOLOAD"
_BUILTIN_MODULE = "posekit.plugins.builtin"
_OWN_DISTRIBUTION = "posekit"


@dataclass(frozen=True)
class LoadFailure:
    """A plugin module that could not be loaded."""

    entry_point: str
    distribution: str
    error: str


class PluginTable:
    """All registered plugins, by kind and name."""

    def __init__(self, records: Iterable[PluginRecord], failures: Iterable[LoadFailure] = ()) -> None:
        self._by_key: dict[tuple[str, str], PluginRecord] = {}
        for rec in records:
            key = (rec.kind, rec.name)
            if key in self._by_key:
                other = self._by_key[key]
                raise PluginError(
                    f"two {rec.kind} plugins are named {rec.name!r}: one from distribution "
                    f"{other.distribution!r}, one from {rec.distribution!r}; uninstall or rename one"
                )
            self._by_key[key] = rec
        self.failures = list(failures)

    def list(self, kind: str | None = None) -> list[PluginRecord]:
        if kind is not None and kind not in PLUGIN_KINDS:
            raise PluginError(f"unknown plugin kind {kind!r}; kinds are {', '.join(PLUGIN_KINDS)}")
        recs = [r for r in self._by_key.values() if kind is None or r.kind == kind]
        return sorted(recs, key=lambda r: (PLUGIN_KINDS.index(r.kind), r.name))

    def get(self, kind: str, name: str) -> PluginRecord:
        try:
            return self._by_key[(kind, name)]
        except KeyError:
            names = ", ".join(r.name for r in self.list(kind)) or "none"
            raise PluginError(f"no {kind} plugin named {name!r}; available: {names}") from None


def _entry_points() -> list[md.EntryPoint]:
    return sorted(md.entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: (ep.dist.name if ep.dist else "", ep.name))


def _dist_name(ep: md.EntryPoint) -> str:
    return ep.dist.name if ep.dist is not None else "?"


def discover(autoload: bool | None = None) -> PluginTable:
    """Load every plugin module and collect its records (uncached)."""
    if autoload is None:
        autoload = os.environ.get(DISABLE_AUTOLOAD_ENV, "") in ("", "0")
    pm = pluggy.PluginManager(PROJECT)
    pm.add_hookspecs(PosekitSpecs)
    failures: list[LoadFailure] = []
    dist_of: dict[int, str] = {}
    own_found = False
    for ep in _entry_points():
        dist = _dist_name(ep)
        is_own = dist.lower() == _OWN_DISTRIBUTION
        if not autoload and not is_own:
            continue
        try:
            module = ep.load()
        except Exception as exc:  # a broken plugin must not break the others
            failures.append(LoadFailure(f"{ep.name} = {ep.value}", dist, f"{type(exc).__name__}: {exc}"))
            warnings.warn(
                f"posekit plugin {ep.name!r} from {dist!r} failed to load and is skipped: "
                f"{type(exc).__name__}: {exc}",
                RuntimeWarning,
                stacklevel=2,
            )
            continue
        own_found |= is_own
        if pm.is_registered(module):
            continue
        pm.register(module, name=f"{dist}:{ep.name}")
        dist_of[id(module)] = dist
    if not own_found:
        # Running from a source tree without installed metadata: same module, same records.
        module = importlib.import_module(_BUILTIN_MODULE)
        if not pm.is_registered(module):
            pm.register(module, name=f"{_OWN_DISTRIBUTION}:builtin")
            dist_of[id(module)] = _OWN_DISTRIBUTION
    records: list[PluginRecord] = []
    for impl in pm.hook.posekit_plugins.get_hookimpls():
        dist = dist_of.get(id(impl.plugin), "?")
        try:
            produced = list(impl.function() or ())
        except Exception as exc:
            failures.append(LoadFailure(impl.plugin_name, dist, f"{type(exc).__name__}: {exc}"))
            warnings.warn(f"posekit plugin module {impl.plugin_name!r} raised while registering: {exc}",
                          RuntimeWarning, stacklevel=2)
            continue
        for rec in produced:
            if not isinstance(rec, PluginRecord):
                raise PluginError(f"{impl.plugin_name}: posekit_plugins must yield PluginRecord, got {rec!r}")
            records.append(replace(rec, distribution=dist))
    return PluginTable(records, failures)


@functools.cache
def plugin_table() -> PluginTable:
    """The process-wide plugin table (discovered on first use)."""
    return discover()


def reset() -> None:
    """Forget the discovered plugins (tests; after installing a plugin)."""
    plugin_table.cache_clear()


def list_plugins(kind: str | None = None) -> list[PluginRecord]:
    """Registered plugins, sorted by kind then name; ``kind`` filters."""
    return plugin_table().list(kind)


def get_record(kind: str, name: str) -> PluginRecord:
    return plugin_table().get(kind, name)


def list_trainable() -> list[PluginRecord]:
    """The detectors that carry a :class:`~posekit.hookspecs.Trainable` capability, sorted by name."""
    return [r for r in plugin_table().list("detector") if r.trainable is not None]


def get_trainable(name: str) -> PluginRecord:
    """The record of trainable detector ``name``.

    Raises:
        PluginError: no detector of that name, or one that cannot be trained; the message
            lists the trainable detectors installed.
    """
    table = plugin_table()
    record = table.get("detector", name)
    if record.trainable is None:
        names = ", ".join(r.name for r in list_trainable()) or "none installed"
        raise PluginError(f"detector {name!r} (from {record.distribution!r}) cannot be trained; "
                          f"trainable detectors: {names}")
    return record


def import_object(target: str, record: PluginRecord) -> Any:
    """Import ``target`` (``"module:attr"``, attr may be dotted) named by ``record``.

    Raises:
        PluginError: naming the plugin, its distribution and what failed to import.
    """
    module_name, _, attr = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except Exception as exc:
        raise PluginError(
            f"{record.kind} plugin {record.name!r} (from {record.distribution!r}) cannot be loaded "
            f"from {target!r}: {type(exc).__name__}: {exc}"
        ) from exc
    return obj


def load_factory(record: PluginRecord) -> Any:
    """Import the plugin's class (the ``module:attr`` of its record)."""
    return import_object(record.factory, record)


def resolve_params(record: PluginRecord, params: dict[str, Any]) -> dict[str, Any]:
    """Defaults overlaid with ``params``, each parsed and checked against the record's declaration.

    Raises:
        ParamError: an unknown parameter name, or a value of the wrong type or out of range.
    """
    assert record.params is not None  # filled in by PluginRecord
    return record.params.resolve(params, owner=f"{record.kind} plugin {record.name!r}")


def get_plugin(kind: str, name: str, **params: Any) -> Any:
    """Build the plugin ``name`` of ``kind`` with its defaults overridden by ``params``."""
    from .interfaces import KINDS

    record = get_record(kind, name)
    factory = load_factory(record)
    merged = resolve_params(record, params)
    try:
        plugin = factory(**merged)
    except PluginError:
        raise
    except (TypeError, ValueError) as exc:
        raise PluginError(f"{kind} plugin {name!r}: bad parameters {merged}: {exc}") from exc
    expected = KINDS[kind]
    if not isinstance(plugin, expected):
        raise PluginError(
            f"{kind} plugin {name!r} from {record.factory!r} built a {type(plugin).__name__}, "
            f"not a posekit {expected.__name__}"
        )
    return plugin
