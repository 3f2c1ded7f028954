"""Typed plugin parameters: one declaration per parameter (name, type, default, range, meaning).

A plugin declares its parameters once, as a :class:`ParamSpec` of :class:`Param`
in a light module (no torch); its registration record and its class both use
that one object, so the two cannot drift apart. Values from the command line
(strings), from ``registry.toml`` (TOML values) or from Python are parsed and
checked against it before any work starts::

    PARAMS = ParamSpec(
        Param("sample_step", 0.05, "voxel size, times the model diameter", above=0, max=1),
        Param("icp", True, "refine the best poses by point-to-plane ICP"),
        Param("detector", "auto", "feature detector", choices=("auto", "sift", "orb")),
    )
    PARAMS.resolve({"sample_step": "0.04"}, owner="pose plugin 'ppf-masked'")
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from typing import Any

from .errors import PluginError

__all__ = ["Param", "ParamSpec", "ParamError", "TYPES"]

#: The parameter types. ``device`` is "cpu", "cuda" or "cuda:N"; ``any`` is not checked.
TYPES = ("bool", "int", "float", "str", "device", "any")
_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")


class ParamError(PluginError):
    """A parameter value that its declaration does not allow."""


def _infer_type(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "str"
    return "any"


def _num(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


@dataclass(frozen=True)
class Param:
    """One parameter of a plugin.

    Attributes:
        name: the key in ``--param KIND.NAME=VALUE`` and in registry.toml.
        default: the value used when none is given (its type is the parameter's unless ``type`` says).
        help: what it means, with its unit ("times the model diameter", "pixels").
        type: one of :data:`TYPES`; "" infers it from ``default``.
        min, max: inclusive bounds of a number.
        above, below: exclusive bounds of a number.
        choices: the allowed values of a ``str`` parameter.
    """

    name: str
    default: Any
    help: str = ""
    type: str = ""
    min: float | None = None
    max: float | None = None
    above: float | None = None
    below: float | None = None
    choices: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "a").isalnum():
            raise ValueError(f"parameter name must be a word of letters, digits and _, got {self.name!r}")
        kind = self.type or _infer_type(self.default)
        if kind not in TYPES:
            raise ValueError(f"parameter {self.name!r}: type must be one of {TYPES}, got {self.type!r}")
        object.__setattr__(self, "type", kind)
        object.__setattr__(self, "choices", tuple(self.choices))
        self.parse(self.default)  # a declaration whose own default it rejects is a bug

    # -- describing ----------------------------------------------------------
    def allowed(self) -> str:
        """What values are allowed, in words: ``"a number > 0 and <= 1"``, ``"true or false"``."""
        if self.type == "bool":
            return "true or false"
        if self.type == "device":
            return "cpu, cuda or cuda:N"
        if self.choices:
            return "one of " + ", ".join(repr(c) if c == "" else c for c in self.choices)
        if self.type in ("int", "float"):
            noun = "an integer" if self.type == "int" else "a number"
            bounds = [f">= {_num(self.min)}" if self.min is not None else "",
                      f"> {_num(self.above)}" if self.above is not None else "",
                      f"<= {_num(self.max)}" if self.max is not None else "",
                      f"< {_num(self.below)}" if self.below is not None else ""]
            bounds = [b for b in bounds if b]
            return noun + (" " + " and ".join(bounds) if bounds else "")
        return "text" if self.type == "str" else "any value"

    # -- checking ------------------------------------------------------------
    def parse(self, value: Any, owner: str = "") -> Any:
        """``value`` (a string from the command line, a TOML or Python value) as this parameter's type.

        Raises:
            ParamError: naming the owner, the parameter, the value and what is allowed.
        """
        try:
            out = self._convert(value)
        except (TypeError, ValueError):
            out = None
            ok = False
        else:
            ok = self._in_range(out)
        if not ok:
            where = f"{owner}: " if owner else ""
            meaning = f" ({self.help})" if self.help else ""
            raise ParamError(f"{where}parameter {self.name}={value!r} is not allowed: "
                             f"expected {self.allowed()}{meaning}")
        return out

    def _convert(self, value: Any) -> Any:
        kind = self.type
        if kind == "any":
            return value
        if kind == "bool":
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
                return value.strip().lower() in _TRUE
            raise ValueError(value)
        if kind in ("str", "device"):
            if not isinstance(value, str):
                raise TypeError(value)
            text = value.strip()
            if len(text) >= 2 and text[0] == text[-1] and text[0] in "\"'":
                text = text[1:-1]  # a TOML-quoted string from the command line
            return text
        if isinstance(value, bool):
            raise TypeError(value)
        if isinstance(value, str):
            value = value.strip()
            value = int(value) if kind == "int" else float(value)
        if kind == "int":
            if isinstance(value, float):
                if not value.is_integer():
                    raise ValueError(value)
                value = int(value)
            if not isinstance(value, int):
                raise TypeError(value)
            return value
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(value)
        return float(value)

    def _in_range(self, value: Any) -> bool:
        if self.type == "device":
            head, _, index = value.partition(":")
            return (head == "cpu" and not index) or (head == "cuda" and (not index or index.isdigit()))
        if self.choices and value not in self.choices:
            return False
        if self.type in ("int", "float"):
            if self.min is not None and value < self.min:
                return False
            if self.max is not None and value > self.max:
                return False
            if self.above is not None and value <= self.above:
                return False
            if self.below is not None and value >= self.below:
                return False
        return True


class ParamSpec:
    """The ordered, typed parameters of one plugin."""

    def __init__(self, *params: Param) -> None:
        names = [p.name for p in params]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"parameters declared twice: {', '.join(dup)}")
        self._params: dict[str, Param] = {p.name: p for p in params}

    @classmethod
    def infer(cls, defaults: Mapping[str, Any]) -> ParamSpec:
        """A declaration from bare defaults (a plugin that declares no types): types from the values."""
        return cls(*(Param(k, v) for k, v in defaults.items()))

    def __iter__(self) -> Iterator[Param]:
        return iter(self._params.values())

    def __len__(self) -> int:
        return len(self._params)

    def __contains__(self, name: object) -> bool:
        return name in self._params

    def __getitem__(self, name: str) -> Param:
        return self._params[name]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ParamSpec) and list(self) == list(other)

    def __hash__(self) -> int:
        return hash(tuple(self))

    def __repr__(self) -> str:
        return f"ParamSpec({', '.join(self._params)})"

    @property
    def defaults(self) -> dict[str, Any]:
        """Name -> default value, in declaration order."""
        return {p.name: p.default for p in self}

    def with_defaults(self, **defaults: Any) -> ParamSpec:
        """The same parameters with other defaults (a variant of a plugin: ppf-full of ppf)."""
        unknown = sorted(set(defaults) - set(self._params))
        if unknown:
            raise ValueError(f"no parameters {', '.join(unknown)} to give defaults to")
        return ParamSpec(*(replace(p, default=defaults.get(p.name, p.default)) for p in self))

    def extended(self, *params: Param) -> ParamSpec:
        """These parameters followed by ``params``."""
        return ParamSpec(*self, *params)

    def resolve(self, values: Mapping[str, Any], owner: str = "") -> dict[str, Any]:
        """Defaults overlaid with ``values``, each parsed and checked.

        Raises:
            ParamError: an unknown name (listing the known ones), or a value its declaration rejects.
        """
        unknown = sorted(set(values) - set(self._params))
        if unknown:
            where = f"{owner} " if owner else ""
            known = ", ".join(self._params) or "none"
            raise ParamError(f"{where}has no parameter {', '.join(map(repr, unknown))}; its parameters are: {known}")
        out = self.defaults
        for name, value in values.items():
            out[name] = self._params[name].parse(value, owner)
        return out

    def describe(self) -> Iterable[tuple[str, str, str, str, str]]:
        """(name, type, default, allowed, meaning) per parameter, for ``posekit plugins --params``."""
        for p in self:
            yield p.name, p.type, json.dumps(p.default), p.allowed(), p.help
