"""The distribution installs posekit and posekit.plugins, nothing else top-level."""
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(conf["packages"])
    found = set()
    for folder, prefix in (("framework", "posekit"), ("plugins", "posekit.plugins")):
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join([prefix, *rel.parts]))
    assert found == listed
    assert all(p == "posekit" or p.startswith("posekit.") for p in listed)


def test_import_posekit_is_light():
    code = "import posekit, posekit.cli, sys; print(sorted(m for m in sys.modules if m.split('.')[0] in {'torch','open3d','onnxruntime','torchvision','cv2','trimesh'}))"
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    for heavy in ("torch", "open3d", "onnxruntime"):
        assert f"| {heavy}\n" not in out.stderr and f"| {heavy}." not in out.stderr
