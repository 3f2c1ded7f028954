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


@pytest.fixture
def fakes(plugin_site):
    """``plugin_site`` with the fake ``faulty`` detector and ``counting`` pose estimator installed (tests._helpers)."""
    from tests._helpers import install_fakes

    install_fakes(plugin_site)
    return plugin_site


@pytest.fixture(scope="session")
def tiny_lmo(tmp_path_factory):
    """A tiny lmo-like dataset (320x240; train_pbr 1x2, val 1x2, test 1x3 images), made once per session."""
    from posekit.synth import SplitSize, generate

    root = tmp_path_factory.mktemp("data") / "lmo-like"
    generate("lmo-like", root, seed=3, sizes={"train_pbr": SplitSize(1, 2), "val": SplitSize(1, 2), "test": SplitSize(1, 3)},
             width=320, height=240, progress=False)
    return root


@pytest.fixture(autouse=True)
def _isolated_caches(tmp_path_factory, monkeypatch):
    """PPF tables and trained models go to per-session temp folders, never the user's cache."""
    base = tmp_path_factory.getbasetemp()
    monkeypatch.setenv("POSEKIT_CACHE", str(base / "cache"))
    monkeypatch.setenv("POSEKIT_STORE", str(base / "store"))


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """The training tests' tiny dataset (two boxes, 128 x 96 images), made once per session."""
    from tests.training.fixtures import tiny_dataset

    return tiny_dataset(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def tiny_datasets(tmp_path_factory):
    """Profile name -> root of its tiny synthetic dataset (tests/synth/_helpers.py's sizes; built lazily)."""
    from posekit.synth import generate

    from .synth._helpers import TINY, TINY_SEED, TINY_SIZE

    root = tmp_path_factory.mktemp("synth")
    built = {}

    def get(profile: str):
        if profile not in built:
            built[profile] = generate(profile, root / profile, TINY_SEED, sizes=TINY, width=TINY_SIZE[0],
                                      height=TINY_SIZE[1], progress=False).root
        return built[profile]

    return get
