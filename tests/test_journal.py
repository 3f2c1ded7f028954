"""posekit.journal: what differs between two provenances."""
from posekit.journal import provenance_differences

PROV = {"posekit_version": "0.1.0", "dataset": "/data/lmo", "split": "test", "detector": "oracle",
        "pose": "ppf-masked", "verifier": "none",
        "params": {"detector": {"min_visib_fract": 0.0}, "pose": {"icp": True, "sample_step": 0.05}}}


def test_the_same_provenance_has_no_differences():
    assert provenance_differences(PROV, dict(PROV)) == []


def test_parameters_are_named_kind_dot_key():
    now = {**PROV, "params": {**PROV["params"], "pose": {"icp": False, "sample_step": 0.05}}}
    assert provenance_differences(PROV, now) == ["pose.icp: true -> false"]
    assert provenance_differences(PROV, {**PROV, "split": "val"}) == ['split: "test" -> "val"']


def test_a_renamed_key_is_a_difference_even_when_its_leaves_look_alike():
    # found by the fuzz test: the key "" flattened to the same names as "params"
    then = {k: v for k, v in PROV.items() if k != "params"} | {"": PROV["params"]}
    diffs = provenance_differences(then, PROV)
    assert 'detector.min_visib_fract: "<unset>" -> 0.0' in diffs
    assert '"".detector.min_visib_fract: 0.0 -> "<unset>"' in diffs


def test_a_key_with_a_newline_is_quoted_on_one_line():
    # found by the fuzz test: a header {"\n": null} printed a line break inside the message
    diffs = provenance_differences({"\n": None} | PROV, PROV)
    assert diffs == ['"\\n": null -> "<unset>"']
