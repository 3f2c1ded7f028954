"""Options shared by several commands."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from ..errors import PosekitError


def registry_path(value: str | None) -> Path:
    """--registry, else $POSEKIT_REGISTRY, else ./registry.toml."""
    return Path(value or os.environ.get("POSEKIT_REGISTRY") or "registry.toml")


def parse_params(values: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """``KIND.KEY=VALUE`` options -> {kind: {key: "VALUE"}}.

    Values stay strings here: each is parsed against the plugin's typed declaration
    (:mod:`posekit.params`) when the plugin is built, before any work starts.
    """
    out: dict[str, dict[str, Any]] = {"detector": {}, "pose": {}, "verifier": {}}
    for item in values:
        name, sep, raw = item.partition("=")
        kind, dot, key = name.partition(".")
        if not sep or not dot or kind not in out or not key:
            raise PosekitError(f"--param {item!r}: expected KIND.KEY=VALUE with KIND one of detector, pose, verifier")
        out[kind][key.strip()] = raw
    return out


def combination_options(f):
    """--registry, --detector, --pose, --verifier, --param, --device."""
    for opt in reversed([
        click.option("--registry", "registry", default=None, help="registry.toml to read (default ./registry.toml)."),
        click.option("--detector", default=None, help="Detector plugin (overrides registry.toml)."),
        click.option("--pose", default=None, help="Pose estimator plugin (overrides registry.toml)."),
        click.option("--verifier", default=None, help="Symmetry resolver plugin (overrides registry.toml)."),
        click.option("--param", "params", multiple=True, metavar="KIND.KEY=VALUE",
                     help="Plugin parameter override, e.g. pose.ref_stride=3 (repeatable)."),
        click.option("--device", type=click.Choice(["cpu", "cuda"]), default=None,
                     help="Device for plugins that take one (torch)."),
    ]):
        f = opt(f)
    return f


def build_pipeline(dataset_name: str, registry: str | None, detector, pose, verifier, params, device):
    """The pipeline of registry.toml's combination for the dataset, with the command line's overrides."""
    from ..manager import get_record
    from ..pipeline import Pipeline
    from ..registry import Registry

    reg = Registry.load(registry_path(registry))
    combo = reg.combination_for(dataset_name).with_overrides(detector=detector, pose=pose, verifier=verifier)
    overrides = parse_params(params)
    if device is not None:
        for kind in ("detector", "pose", "verifier"):
            if "device" in get_record(kind, combo.plugin(kind)).defaults:
                overrides[kind].setdefault("device", device)
    return Pipeline(combo, overrides)
