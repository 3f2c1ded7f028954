"""Shared test helpers."""
from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from posekit import manager


def write_dist(root: Path, name: str, entry_points: dict[str, str], modules: dict[str, str] | None = None) -> Path:
    """Create an installed-looking distribution (a .dist-info with entry_points.txt) under root.

    This is what pip writes: importlib.metadata finds it on sys.path exactly as
    it finds a pip-installed plugin.
    """
    dist = root / f"{name.replace('-', '_')}-0.1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1.0\n")
    lines = ["[posekit]"] + [f"{k} = {v}" for k, v in entry_points.items()]
    (dist / "entry_points.txt").write_text("\n".join(lines) + "\n")
    for mod, src in (modules or {}).items():
        path = root / (mod.replace(".", "/") + ".py")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(src))
    return dist


@pytest.fixture
def plugin_site(tmp_path, monkeypatch):
    """A folder on sys.path to install fake plugin distributions into; plugin cache reset around."""
    import importlib

    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    manager.reset()
    yield site
    manager.reset()
