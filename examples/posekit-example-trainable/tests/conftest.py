"""The plugin registered as pip would install it (a dist-info with the entry point), for the tests here."""
import importlib

import pytest

from posekit import manager


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """posekit sees this package through its ``posekit`` entry point for the test's duration."""
    dist = tmp_path / "posekit_example_trainable-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: posekit-example-trainable\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text("[posekit]\nexample-trainable = posekit_example_trainable.plugin\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    manager.reset()
    yield
    manager.reset()
