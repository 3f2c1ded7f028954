"""The example package in examples/ is discovered through a real entry point and runs."""
from pathlib import Path

import posekit
from posekit import manager
from posekit.testing import box_scene_frame
from tests.conftest import write_dist

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "posekit-example-detector"


def test_example_entry_point_matches_its_pyproject():
    text = (EXAMPLE / "pyproject.toml").read_text()
    assert '[project.entry-points.posekit]\nexample = "posekit_example_detector.plugin"' in text


def test_example_discovered_and_runs(plugin_site, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE / "src"))
    write_dist(plugin_site, "posekit-example-detector", {"example": "posekit_example_detector.plugin"})
    rec = manager.get_record("detector", "depth-blobs")
    assert rec.distribution == "posekit-example-detector"
    frame, mask = box_scene_frame()
    det = posekit.get_plugin("detector", "depth-blobs", obj_id=1)
    found = det.detect(frame)
    assert len(found) == 1 and found[0].obj_id == 1
    assert (found[0].mask & mask).sum() / mask.sum() > 0.9
