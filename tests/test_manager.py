import pytest

import posekit
from posekit import manager
from posekit.errors import PluginError
from tests.conftest import write_dist

PLUGIN_SRC = '''
import posekit

@posekit.hookimpl
def posekit_plugins():
    yield posekit.PluginRecord(name={name!r}, kind="detector", factory="{factory}",
                               summary="test plugin", defaults={{"k": 1}})
'''

DETECTOR_SRC = '''
import posekit

class Nothing(posekit.Detector):
    name = "nothing"
    def detect(self, frame):
        return []
'''


def test_builtins_listed_without_heavy_imports():
    import subprocess
    import sys

    code = (
        "import sys, posekit; posekit.list_plugins();"
        "bad=[m for m in ('torch','open3d','onnxruntime','torchvision') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_builtin_records_come_from_posekit():
    recs = posekit.list_plugins("verifier")
    assert any(r.name == "none" and r.distribution == "posekit" for r in recs)


def test_third_party_discovered_through_entry_point(plugin_site):
    write_dist(plugin_site, "thirdparty-det", {"tp": "tp_plugin"},
               {"tp_plugin": PLUGIN_SRC.format(name="tp", factory="tp_impl:Nothing"), "tp_impl": DETECTOR_SRC})
    rec = manager.get_record("detector", "tp")
    assert rec.distribution == "thirdparty-det"
    det = posekit.get_plugin("detector", "tp", k=5)
    assert det.params == {"k": 5}
    with pytest.raises(PluginError, match="no parameter 'zz'"):
        posekit.get_plugin("detector", "tp", zz=1)


def test_autoload_can_be_disabled(plugin_site, monkeypatch):
    write_dist(plugin_site, "thirdparty-det", {"tp": "tp_plugin2"},
               {"tp_plugin2": PLUGIN_SRC.format(name="tp2", factory="x:y")})
    monkeypatch.setenv("POSEKIT_DISABLE_PLUGIN_AUTOLOAD", "1")
    names = {r.name for r in manager.discover().list()}
    assert "tp2" not in names and "none" in names
    monkeypatch.setenv("POSEKIT_DISABLE_PLUGIN_AUTOLOAD", "0")
    assert "tp2" in {r.name for r in manager.discover().list()}


def test_duplicate_names_name_both_distributions(plugin_site):
    write_dist(plugin_site, "dist-a", {"a": "dup_a"}, {"dup_a": PLUGIN_SRC.format(name="dup", factory="x:y")})
    write_dist(plugin_site, "dist-b", {"b": "dup_b"}, {"dup_b": PLUGIN_SRC.format(name="dup", factory="x:y")})
    with pytest.raises(PluginError, match="dist-a.*dist-b"):
        manager.discover()


def test_broken_plugin_is_reported_and_skipped(plugin_site):
    write_dist(plugin_site, "broken-dist", {"broken": "broken_mod"}, {"broken_mod": "raise ImportError('no numpy 7')\n"})
    with pytest.warns(RuntimeWarning, match="broken.*failed to load"):
        table = manager.discover()
    assert [f.distribution for f in table.failures] == ["broken-dist"]
    assert "none" in {r.name for r in table.list()}


def test_unknown_plugin_and_kind_errors():
    with pytest.raises(PluginError, match="no detector plugin named 'nope'"):
        posekit.get_plugin("detector", "nope")
    with pytest.raises(PluginError, match="unknown plugin kind"):
        posekit.list_plugins("sorter")


def test_factory_that_is_not_a_plugin(plugin_site):
    write_dist(plugin_site, "wrong-dist", {"w": "wrong_plugin"},
               {"wrong_plugin": PLUGIN_SRC.format(name="wrong", factory="collections:OrderedDict")})
    with pytest.raises(PluginError, match="not a posekit Detector"):
        posekit.get_plugin("detector", "wrong", k=1)


def test_record_validation():
    with pytest.raises(ValueError, match="module:attr"):
        posekit.PluginRecord(name="x", kind="detector", factory="nocolon")
    with pytest.raises(ValueError, match="kind"):
        posekit.PluginRecord(name="x", kind="other", factory="a:b")
