"""registry.toml: the per-dataset choice of detector, pose estimator and verifier.

Schema (every key optional unless stated)::

    [defaults]                      # used for datasets without an entry
    detector = "oracle"
    pose = "ppf-masked"
    verifier = "none"

    [datasets.lmo]                  # the dataset folder's name
    detector = "maskrcnn"           # required in an entry
    pose = "ppf-masked"             # required in an entry
    verifier = "none"
    trainset = "cutpaste+pbr"       # which trained detector of the model store
    pinned = false                  # true: `posekit select` never overwrites it
    [datasets.lmo.params.detector]  # parameters per kind: detector, pose, verifier
    backbone = "resnet50"
    [[datasets.lmo.candidates]]     # every candidate the selector scored
    detector = "maskrcnn"
    trainset = "cutpaste"
    map50 = 0.91
    [datasets.lmo.provenance]       # who chose it and when
    posekit_version = "0.1.0"
    date = "2026-12-13"

Reading validates every key and value and names the file, key and line of
the first problem. Writing goes through tomlkit, so comments and ordering that
a user wrote survive, and is atomic (temporary file, then rename).
"""
from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomlkit
import tomlkit.exceptions
from tomlkit.items import Table

from .errors import RegistryError
from .fileio import atomic_write
from .hookspecs import PLUGIN_KINDS
from .params import ParamError, ParamSpec

__all__ = ["BUILTIN_DEFAULTS", "Combination", "DatasetEntry", "Registry"]

#: What runs when neither the registry nor the command line says otherwise. No detector: the
#: ground-truth ``oracle`` must be asked for by name, and a trained one is chosen by ``posekit select``.
BUILTIN_DEFAULTS = {"detector": "", "pose": "ppf-masked", "verifier": "none"}

_TOP_KEYS = {"defaults", "datasets"}
_DEFAULT_KEYS = {"detector", "pose", "verifier", "params"}
_ENTRY_KEYS = {"detector", "pose", "verifier", "trainset", "pinned", "params", "candidates", "provenance"}
_SCALAR = (str, int, float, bool)


@dataclass(frozen=True)
class Combination:
    """One pipeline: plugin names per kind and their parameters."""

    detector: str
    pose: str
    verifier: str = "none"
    params: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    trainset: str | None = None

    def plugin(self, kind: str) -> str:
        return {"detector": self.detector, "pose": self.pose, "verifier": self.verifier}[kind]

    def params_for(self, kind: str) -> dict[str, Any]:
        return dict(self.params.get(kind, {}))

    def label(self) -> str:
        """Short text such as ``maskrcnn+ppf-masked`` (verifier added when not none)."""
        parts = [self.detector, self.pose]
        if self.verifier != "none":
            parts.append(self.verifier)
        return "+".join(parts)

    def with_overrides(self, **names: str | None) -> Combination:
        """The same combination with some plugin names replaced (None keeps).

        A replaced plugin's parameters are dropped: they belonged to the old one.
        """
        params = {k: dict(v) for k, v in self.params.items()}
        values = {"detector": self.detector, "pose": self.pose, "verifier": self.verifier}
        for kind, name in names.items():
            if kind not in values:
                raise ValueError(f"unknown plugin kind {kind!r}")
            if name is not None and name != values[kind]:
                values[kind] = name
                params.pop(kind, None)
        trainset = self.trainset if values["detector"] == self.detector else None
        return Combination(params=params, trainset=trainset, **values)


@dataclass(frozen=True)
class DatasetEntry:
    """A dataset's entry in the registry."""

    combination: Combination
    pinned: bool = False
    candidates: tuple[Mapping[str, Any], ...] = ()
    provenance: Mapping[str, Any] = field(default_factory=dict)


def _line_of(text: str, table: str, key: str | None = None, occurrence: int = 0) -> int:
    """1-based line of ``key`` inside table ``table`` (dotted), else of the table header.

    Handles plain ``[a.b]`` and array ``[[a.b]]`` headers; ``occurrence`` picks the
    n-th array element. Returns 0 when not found.
    """
    header = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
    current, seen, header_line = "", -1, 0
    for number, line in enumerate(text.splitlines(), start=1):
        m = header.match(line)
        if m:
            name = re.sub(r"\s*\.\s*", ".", m.group(1)).replace('"', "")
            if key is not None and name == f"{table}.{key}":
                return number  # the key is itself a sub-table
            current = name
            if name == table:
                seen += 1
                if seen == occurrence:
                    header_line = number
            continue
        in_table = current == table and seen == occurrence
        if key is not None and in_table and re.match(rf"^\s*\"?{re.escape(key)}\"?\s*=", line):
            return number
    if header_line:
        return header_line
    # Not under its own header (dotted keys or inline tables): first mention of the key.
    if key is not None:
        for number, line in enumerate(text.splitlines(), start=1):
            if re.match(rf"^\s*\"?{re.escape(key)}\"?\s*=", line):
                return number
    return 0


class _Checker:
    """Validates a parsed registry; errors carry file, key and line."""

    def __init__(self, path: Path, text: str, known: Mapping[str, Mapping[str, ParamSpec]] | None) -> None:
        # known: kind -> plugin name -> its parameter declaration (None: do not check names)
        self.path, self.text, self.known = path, text, known

    def fail(self, table: str, key: str | None, problem: str, occurrence: int = 0) -> None:
        line = _line_of(self.text, table, key, occurrence)
        where = f"{table}.{key}" if key else table
        at = f", line {line}" if line else ""
        raise RegistryError(f"{self.path}{at}: key '{where}': {problem}")

    def plugin_name(self, table: str, key: str, value: Any) -> None:
        if not isinstance(value, str):
            self.fail(table, key, f"must be a plugin name (a string), got {type(value).__name__} {value!r}")
        if self.known is not None and value not in self.known[key]:
            names = ", ".join(sorted(self.known[key])) or "none installed"
            self.fail(table, key, f"no {key} plugin named {value!r}; available: {names}")

    def params(self, table: str, value: Any, names: Mapping[str, Any]) -> None:
        """Check a ``params`` table; ``names`` gives the plugin chosen per kind."""
        if not isinstance(value, Mapping):
            self.fail(table, "params", f"must be a table of per-kind tables, got {value!r}")
        for kind, sub in value.items():
            if kind not in PLUGIN_KINDS:
                self.fail(f"{table}.params", kind, f"unknown kind; use one of {', '.join(PLUGIN_KINDS)}")
            if not isinstance(sub, Mapping):
                self.fail(f"{table}.params", kind, f"must be a table of parameters, got {sub!r}")
            plugin = names.get(kind, BUILTIN_DEFAULTS[kind])
            if not plugin and sub:
                self.fail(f"{table}.params", kind, f"sets {kind} parameters but the table names no {kind}")
            allowed = None if self.known is None else self.known[kind].get(plugin)
            for key, val in sub.items():
                if allowed is None:
                    continue
                if key not in allowed:
                    listed = ", ".join(p.name for p in allowed) or "none"
                    self.fail(f"{table}.params.{kind}", key,
                              f"{kind} plugin {plugin!r} has no such parameter; its parameters: {listed}")
                try:
                    allowed[key].parse(val)
                except ParamError as exc:
                    self.fail(f"{table}.params.{kind}", key, f"{kind} plugin {plugin!r}: {exc}")

    def check(self, doc: Mapping[str, Any]) -> None:
        for key in doc:
            if key not in _TOP_KEYS:
                self.fail(key, None, f"unknown top-level key; allowed: {', '.join(sorted(_TOP_KEYS))}")
        defaults = doc.get("defaults", {})
        if not isinstance(defaults, Mapping):
            self.fail("defaults", None, "must be a table")
        for key, value in defaults.items():
            if key not in _DEFAULT_KEYS:
                self.fail("defaults", key, f"unknown key; allowed: {', '.join(sorted(_DEFAULT_KEYS))}")
            if key == "params":
                self.params("defaults", value, defaults)
            else:
                self.plugin_name("defaults", key, value)
        datasets = doc.get("datasets", {})
        if not isinstance(datasets, Mapping):
            self.fail("datasets", None, "must be a table of dataset tables")
        for name, entry in datasets.items():
            self.entry(f"datasets.{name}", entry)

    def entry(self, table: str, entry: Any) -> None:
        if not isinstance(entry, Mapping):
            self.fail(table, None, f"must be a table, got {entry!r}")
        for key, value in entry.items():
            if key not in _ENTRY_KEYS:
                self.fail(table, key, f"unknown key; allowed: {', '.join(sorted(_ENTRY_KEYS))}")
            if key in ("detector", "pose", "verifier"):
                self.plugin_name(table, key, value)
            elif key == "pinned" and not isinstance(value, bool):
                self.fail(table, key, f"must be true or false, got {value!r}")
            elif key == "trainset" and not isinstance(value, str):
                self.fail(table, key, f"must be a string, got {value!r}")
            elif key == "params":
                self.params(table, value, entry)
            elif key == "provenance" and not isinstance(value, Mapping):
                self.fail(table, key, "must be a table")
            elif key == "candidates":
                self.candidates(table, value)
        for required in ("detector", "pose"):
            if required not in entry:
                self.fail(table, None, f"missing required key '{required}'")

    def candidates(self, table: str, value: Any) -> None:
        if not isinstance(value, list):
            self.fail(table, "candidates", "must be an array of tables ([[...candidates]])")
        for i, cand in enumerate(value):
            if not isinstance(cand, Mapping):
                self.fail(f"{table}.candidates", None, f"element {i} must be a table", occurrence=i)
            for key, val in cand.items():
                if not isinstance(val, _SCALAR) and not isinstance(val, Mapping):
                    self.fail(f"{table}.candidates", key, f"must be a value, got {val!r}", occurrence=i)


def _plain(value: Any) -> Any:
    """tomlkit items -> plain Python values."""
    return value.unwrap() if hasattr(value, "unwrap") else value


class Registry:
    """A registry.toml file, parsed and validated; edits keep the user's formatting."""

    def __init__(self, path: Path, doc: tomlkit.TOMLDocument, exists: bool = True) -> None:
        self.path = Path(path)
        self._doc = doc
        #: Whether the file existed when loaded (a missing default registry is an empty one).
        self.exists = exists

    # -- reading -----------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike[str], *, check_plugins: bool = True, required: bool = False) -> Registry:
        """Parse and validate ``path``.

        Args:
            path: the registry file.
            check_plugins: check plugin names and parameters against the registered plugins.
            required: a missing file is an error (a registry the user named); otherwise
                it is an empty registry.

        Raises:
            RegistryError: naming the file (and the line and key of a problem).
        """
        path = Path(path)
        if path.is_dir():
            raise RegistryError(f"{path}: is a folder; give the registry file (registry.toml)")
        if not path.exists():
            if required:
                raise RegistryError(f"{path}: registry file not found; check the path, or write one with "
                                    f"`posekit select --dataset DIR --registry {path}`")
            return cls(path, tomlkit.document(), exists=False)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise RegistryError(f"{path}: cannot read: {exc}") from exc
        try:
            doc = tomlkit.parse(text)
        except tomlkit.exceptions.ParseError as exc:
            raise RegistryError(f"{path}, line {exc.line}, column {exc.col}: not valid TOML: {exc}") from None
        known = None
        if check_plugins:
            from .manager import list_plugins

            known = {kind: {r.name: r.params for r in list_plugins(kind)} for kind in PLUGIN_KINDS}
        _Checker(path, text, known).check(_plain(doc))
        return cls(path, doc)

    @property
    def datasets(self) -> list[str]:
        return list(self._doc.get("datasets", {}))

    def entry(self, dataset: str) -> DatasetEntry | None:
        raw = _plain(self._doc.get("datasets", {})).get(dataset)
        if raw is None:
            return None
        combo = Combination(
            detector=raw["detector"],
            pose=raw["pose"],
            verifier=raw.get("verifier", "none"),
            params={k: dict(v) for k, v in raw.get("params", {}).items()},
            trainset=raw.get("trainset"),
        )
        return DatasetEntry(
            combination=combo,
            pinned=bool(raw.get("pinned", False)),
            candidates=tuple(raw.get("candidates", ())),
            provenance=dict(raw.get("provenance", {})),
        )

    def defaults(self) -> Combination:
        raw = _plain(self._doc.get("defaults", {}))
        names = {k: raw.get(k, v) for k, v in BUILTIN_DEFAULTS.items()}
        return Combination(params={k: dict(v) for k, v in raw.get("params", {}).items()}, **names)

    def combination_for(self, dataset: str) -> Combination:
        """The dataset's entry, else the registry's defaults, else the built-in ones (no detector)."""
        entry = self.entry(dataset)
        return entry.combination if entry is not None else self.defaults()

    @property
    def has_defaults(self) -> bool:
        """Whether the file has a [defaults] table."""
        return "defaults" in self._doc

    def source_of(self, dataset: str) -> str:
        """Where :meth:`combination_for` takes the dataset's combination from, in words."""
        if not self.exists:
            return f"{self.path} does not exist"
        if self.entry(dataset) is not None:
            return f"{self.path} [datasets.{dataset}]"
        if "defaults" in self._doc:
            return f"{self.path} [defaults] (no [datasets.{dataset}] entry)"
        return f"{self.path} has no [datasets.{dataset}] entry and no [defaults]"

    # -- writing -----------------------------------------------------------
    def set_entry(self, dataset: str, entry: DatasetEntry) -> bool:
        """Store ``entry`` for ``dataset``; returns False (and changes nothing) if pinned."""
        current = self.entry(dataset)
        if current is not None and current.pinned:
            return False
        if "datasets" not in self._doc:
            self._doc["datasets"] = tomlkit.table(is_super_table=True)
        datasets = self._doc["datasets"]
        table = datasets.get(dataset) if dataset in datasets else None
        if not isinstance(table, Table):
            table = tomlkit.table()
            datasets[dataset] = table
        combo = entry.combination
        for key in list(table.keys()):
            if key in ("params", "candidates", "provenance", "trainset"):
                del table[key]
        table["detector"] = combo.detector
        table["pose"] = combo.pose
        table["verifier"] = combo.verifier
        if combo.trainset is not None:
            table["trainset"] = combo.trainset
        table["pinned"] = entry.pinned
        if any(combo.params.values()):
            params = tomlkit.table(is_super_table=True)
            for kind in PLUGIN_KINDS:
                if combo.params.get(kind):
                    sub = tomlkit.table()
                    sub.update(dict(combo.params[kind]))
                    params[kind] = sub
            table["params"] = params
        if entry.candidates:
            aot = tomlkit.aot()
            for cand in entry.candidates:
                item = tomlkit.table()
                item.update(dict(cand))
                aot.append(item)
            table["candidates"] = aot
        if entry.provenance:
            prov = tomlkit.table()
            prov.update(dict(entry.provenance))
            table["provenance"] = prov
        return True

    def dumps(self) -> str:
        return tomlkit.dumps(self._doc)

    def save(self, path: str | os.PathLike[str] | None = None) -> Path:
        """Write atomically (a temporary file in the same folder, then rename)."""
        target = Path(path) if path is not None else self.path
        atomic_write(target, self.dumps())
        return target
