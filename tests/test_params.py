"""Typed plugin parameters (posekit.params): parsing, ranges, messages, and their use by records and classes."""
from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

import posekit
from posekit.manager import get_plugin, get_record, list_plugins, load_factory
from posekit.params import Param, ParamError, ParamSpec

SPEC = ParamSpec(
    Param("icp", True, "refine by ICP"),
    Param("step", 0.05, "voxel size, times the diameter", above=0, max=1),
    Param("count", 3, "how many", min=1, max=10),
    Param("mode", "auto", "which", choices=("auto", "sift", "orb")),
    Param("device", "cpu", "torch device", type="device"),
    Param("path", "", "a file"),
)


@pytest.mark.parametrize("raw, value", [("false", False), ("False", False), ("FALSE", False), ("no", False),
                                        ("0", False), ("off", False), ("true", True), ("True", True), ("yes", True),
                                        ("1", True), (" on ", True), (False, False), (True, True)])
def test_bool_spellings(raw, value):
    assert SPEC["icp"].parse(raw) is value


@pytest.mark.parametrize("raw", ["maybe", "", "2", 1, 0, 0.0, None])
def test_bool_rejects(raw):
    with pytest.raises(ParamError, match=r"parameter icp=.* is not allowed: expected true or false \(refine by ICP\)"):
        SPEC["icp"].parse(raw)


def test_numbers_parse_from_strings_and_check_ranges():
    assert SPEC["step"].parse("0.04") == 0.04
    assert SPEC["step"].parse(1) == 1.0 and isinstance(SPEC["step"].parse(1), float)
    assert SPEC["count"].parse("7") == 7
    assert SPEC["count"].parse(4.0) == 4 and isinstance(SPEC["count"].parse(4.0), int)
    for bad in ("abc", "0", "-1", "1.5", "nan", "inf", True, None):
        with pytest.raises(ParamError, match=r"expected a number > 0 and <= 1"):
            SPEC["step"].parse(bad)
    for bad in ("3.5", "0", "11", "x", 2.5, False):
        with pytest.raises(ParamError, match=r"expected an integer >= 1 and <= 10"):
            SPEC["count"].parse(bad)


def test_choices_device_and_text():
    assert SPEC["mode"].parse("orb") == "orb"
    assert SPEC["mode"].parse('"sift"') == "sift"  # TOML-quoted on the command line
    with pytest.raises(ParamError, match="expected one of auto, sift, orb"):
        SPEC["mode"].parse("surf")
    assert [SPEC["device"].parse(v) for v in ("cpu", "cuda", "cuda:1")] == ["cpu", "cuda", "cuda:1"]
    for bad in ("gpu", "cuda:x", "cpu:0", 3):
        with pytest.raises(ParamError, match="expected cpu, cuda or cuda:N"):
            SPEC["device"].parse(bad)
    assert SPEC["path"].parse("a b/c.json") == "a b/c.json"
    with pytest.raises(ParamError, match="expected text"):
        SPEC["path"].parse(3)


def test_resolve_overlays_defaults_and_names_the_owner():
    out = SPEC.resolve({"icp": "False", "count": "2"}, owner="pose plugin 'x'")
    assert out == {"icp": False, "step": 0.05, "count": 2, "mode": "auto", "device": "cpu", "path": ""}
    with pytest.raises(ParamError, match=r"^pose plugin 'x': parameter step='-1' is not allowed"):
        SPEC.resolve({"step": "-1"}, owner="pose plugin 'x'")
    with pytest.raises(ParamError, match=r"pose plugin 'x' has no parameter 'stpe'; its parameters are: icp, step"):
        SPEC.resolve({"stpe": 1}, owner="pose plugin 'x'")


def test_with_defaults_and_declaration_errors():
    other = SPEC.with_defaults(count=5)
    assert other.defaults["count"] == 5 and SPEC.defaults["count"] == 3
    assert other["count"].max == 10
    with pytest.raises(ValueError, match="no parameters nope"):
        SPEC.with_defaults(nope=1)
    with pytest.raises(ParamError):  # a default its own declaration rejects
        Param("n", 0, min=1)
    with pytest.raises(ValueError, match="declared twice: a"):
        ParamSpec(Param("a", 1), Param("a", 2))


def test_inferred_from_bare_defaults():
    rec = posekit.PluginRecord(name="x", kind="detector", factory="m:X", defaults={"k": 3, "on": False, "s": "a"})
    assert [(p.name, p.type) for p in rec.params] == [("k", "int"), ("on", "bool"), ("s", "str")]
    assert rec.params.resolve({"on": "true", "k": "4"}) == {"k": 4, "on": True, "s": "a"}
    with pytest.raises(ValueError, match="not both"):
        posekit.PluginRecord(name="x", kind="detector", factory="m:X", defaults={"k": 1},
                             params=ParamSpec(Param("k", 2)))


def test_every_builtin_declares_meanings_and_its_class_uses_the_same_declaration():
    for rec in list_plugins():
        if rec.distribution != "posekit":
            continue
        for p in rec.params:
            assert p.help, f"{rec.kind} {rec.name}: parameter {p.name} has no meaning"
        cls = load_factory(rec)
        if rec.params:
            assert cls.params_spec is rec.params, f"{rec.kind} {rec.name}"


def test_get_plugin_checks_values_before_building():
    est = get_plugin("pose", "ppf-masked", icp="False", ref_stride="3")
    assert est.params["icp"] is False and est.params["ref_stride"] == 3
    with pytest.raises(ParamError, match=r"pose plugin 'ppf-masked': parameter sample_step='abc' is not allowed: "
                                         r"expected a number > 0"):
        get_plugin("pose", "ppf-masked", sample_step="abc")
    with pytest.raises(ParamError, match=r"parameter min_visib_fract=2 is not allowed: expected a number >= 0 and <= 1"):
        get_plugin("detector", "oracle", min_visib_fract=2)
    # Built directly, the class applies the same declaration.
    cls = load_factory(get_record("pose", "ppf-full"))
    assert cls().params["max_partners"] == 0
    with pytest.raises(ParamError, match="ppf-full"):
        cls(icp="maybe")


@given(st.text(max_size=12))
def test_fuzz_any_string_is_parsed_or_refused_cleanly(raw):
    for p in SPEC:
        try:
            value = p.parse(raw)
        except ParamError as exc:
            assert p.name in str(exc) and "\n" not in str(exc).strip()
        else:
            assert p.parse(value) == value  # parsing is idempotent
            if p.type == "float":
                assert math.isfinite(value)


def test_registry_values_are_checked_against_the_declaration(tmp_path):
    from posekit.errors import RegistryError
    from posekit.registry import Registry

    path = tmp_path / "registry.toml"
    path.write_text('[datasets.lmo]\ndetector = "oracle"\npose = "ppf-masked"\n\n'
                    '[datasets.lmo.params.pose]\nicp = false\nsample_step = -1\n')
    with pytest.raises(RegistryError, match=r"registry.toml, line 7: key 'datasets.lmo.params.pose.sample_step': "
                                            r"pose plugin 'ppf-masked': parameter sample_step=-1 is not allowed"):
        Registry.load(path)
    path.write_text('[datasets.lmo]\ndetector = "oracle"\npose = "ppf-masked"\n\n[datasets.lmo.params.pose]\nicp = false\n')
    assert Registry.load(path).combination_for("lmo").params_for("pose") == {"icp": False}
