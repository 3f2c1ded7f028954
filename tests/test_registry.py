import pytest

from posekit.errors import RegistryError
from posekit.registry import Combination, DatasetEntry, Registry
from tests.conftest import write_dist

GOOD = """# my comment on top
[defaults]
detector = "none-det"
pose = "none-pose"

[datasets.lmo]   # a trailing comment
detector = "d1"
pose = "p1"
pinned = false
"""

KNOWN_OFF = dict(check_plugins=False)


def write(tmp_path, text, name="registry.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_read_entries_and_defaults(tmp_path):
    reg = Registry.load(write(tmp_path, GOOD), **KNOWN_OFF)
    assert reg.datasets == ["lmo"]
    assert reg.combination_for("lmo") == Combination("d1", "p1", "none")
    assert reg.combination_for("other").detector == "none-det"


def test_missing_file_is_empty_registry(tmp_path):
    reg = Registry.load(tmp_path / "absent.toml")
    assert reg.datasets == [] and reg.combination_for("x").pose == "ppf-masked"


@pytest.mark.parametrize(
    "text, key, line",
    [
        ('[datasets.lmo]\ndetector = "d"\npose = "p"\ncolour = "red"\n', "datasets.lmo.colour", 4),
        ('[datasets.lmo]\ndetector = "d"\npose = "p"\npinned = "yes"\n', "datasets.lmo.pinned", 4),
        ('[datasets.lmo]\ndetector = 3\npose = "p"\n', "datasets.lmo.detector", 2),
        ('\n[datasets.lmo]\ndetector = "d"\n', "datasets.lmo", 2),
        ('[nonsense]\nx = 1\n', "nonsense", 1),
        ('[datasets.lmo]\ndetector = "d"\npose = "p"\n[datasets.lmo.params.sorter]\nx = 1\n', "datasets.lmo.params.sorter", 4),
    ],
)
def test_malformed_names_file_key_line(tmp_path, text, key, line):
    path = write(tmp_path, text)
    with pytest.raises(RegistryError) as err:
        Registry.load(path, **KNOWN_OFF)
    msg = str(err.value)
    assert str(path) in msg and f"'{key}'" in msg and f"line {line}" in msg


def test_bad_toml_syntax_names_line(tmp_path):
    path = write(tmp_path, '[datasets.lmo]\ndetector = "d\n')
    with pytest.raises(RegistryError, match=r"line 2.*not valid TOML"):
        Registry.load(path, **KNOWN_OFF)


def test_unknown_plugin_name_is_error(tmp_path, plugin_site):
    src = """
import posekit
@posekit.hookimpl
def posekit_plugins():
    yield posekit.PluginRecord(name="d1", kind="detector", factory="x:y")
    yield posekit.PluginRecord(name="p1", kind="pose", factory="x:y")
"""
    write_dist(plugin_site, "fake-plugins", {"f": "fake_reg_plugins"}, {"fake_reg_plugins": src})
    path = write(tmp_path, '[datasets.lmo]\ndetector = "d1"\npose = "p1"\nverifier = "nosuch"\n')
    with pytest.raises(RegistryError, match=r"line 4.*no verifier plugin named 'nosuch'"):
        Registry.load(path)


def test_unknown_parameter_of_a_plugin(tmp_path):
    path = write(tmp_path, '[defaults]\nverifier = "none"\n[defaults.params.verifier]\nfoo = 1\n')
    with pytest.raises(RegistryError, match=r"line 4.*'defaults.params.verifier.foo'.*no such parameter"):
        Registry.load(path)


def test_write_keeps_comments_and_is_atomic(tmp_path):
    path = write(tmp_path, GOOD)
    reg = Registry.load(path, **KNOWN_OFF)
    entry = DatasetEntry(
        Combination("d2", "p2", "v2", params={"pose": {"device": "cpu"}}, trainset="cutpaste"),
        candidates=({"detector": "d2", "trainset": "cutpaste", "map50": 0.9},
                    {"detector": "d1", "trainset": "cutpaste", "map50": 0.8}),
        provenance={"posekit_version": "0.1.0", "date": "2026-12-13"},
    )
    assert reg.set_entry("lmo", entry)
    assert reg.set_entry("tless", entry)
    reg.save()
    text = path.read_text()
    assert "# my comment on top" in text and "# a trailing comment" in text
    assert [p.name for p in tmp_path.iterdir()] == ["registry.toml"]  # no temp file left
    again = Registry.load(path, **KNOWN_OFF)
    got = again.entry("tless")
    assert got.combination == entry.combination
    assert [c["map50"] for c in got.candidates] == [0.9, 0.8]
    assert got.provenance["date"] == "2026-12-13"
    assert again.entry("lmo").combination.verifier == "v2"


def test_pinned_entry_is_never_overwritten(tmp_path):
    path = write(tmp_path, '[datasets.lmo]\ndetector = "mine"  # by hand\npose = "p"\npinned = true\n')
    reg = Registry.load(path, **KNOWN_OFF)
    assert not reg.set_entry("lmo", DatasetEntry(Combination("other", "p")))
    reg.save()
    assert 'detector = "mine"  # by hand' in path.read_text()


def test_overrides_drop_stale_params():
    combo = Combination("maskrcnn", "ppf-masked", params={"detector": {"a": 1}, "pose": {"b": 2}}, trainset="cutpaste")
    new = combo.with_overrides(detector="oracle", pose=None)
    assert new.detector == "oracle" and new.params == {"pose": {"b": 2}} and new.trainset is None
    assert combo.label() == "maskrcnn+ppf-masked"


def test_shipped_registry_is_valid():
    from pathlib import Path

    reg = Registry.load(Path(__file__).resolve().parents[1] / "registry.toml", check_plugins=False)
    assert reg.defaults().pose == "ppf-masked"
