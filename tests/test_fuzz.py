"""Fuzzing the readers: malformed inputs raise posekit's own errors, nothing else.

Each test feeds hypothesis-made inputs to one reader: the BOP dataset reader
(its JSON files mutated from real ones, or replaced by arbitrary JSON or
bytes), the results CSV reader and journal recovery, registry.toml parsing,
and detection files. Any exception other than a :class:`PosekitError`
subclass fails the test.
"""
from __future__ import annotations

import json
import shutil
import string
from pathlib import Path

import numpy as np
import pytest
import tomlkit
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from posekit.datasets import BopDataset
from posekit.detections_io import read_detections
from posekit.errors import PosekitError
from posekit.journal import ResultsJournal
from posekit.registry import Registry
from posekit.results import HEADER, ResultRow, format_row, read_results

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])

json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**20), st.floats(allow_nan=True),
                      st.text(max_size=8), st.sampled_from(["0", "1", "-1", "1e999", "NaN", ""]))
json_value = st.recursive(json_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=10), st.dictionaries(st.text(max_size=5) | st.sampled_from(["0", "1", "obj_id"]),
                                                  inner, max_size=5)), max_leaves=20)


@st.composite
def mutated(draw, doc, depth=0):
    """``doc`` with one random sub-value replaced (or a key removed, or a list cut)."""
    if depth > 6 or not isinstance(doc, (dict, list)) or not doc or draw(st.integers(0, 4)) == 0:
        return draw(json_value)
    if isinstance(doc, dict):
        key = draw(st.sampled_from(sorted(doc)))
        out = dict(doc)
        action = draw(st.integers(0, 5))
        if action == 0:
            del out[key]
        elif action == 1:
            out[draw(st.text(max_size=4))] = out.pop(key)
        else:
            out[key] = draw(mutated(doc[key], depth + 1))
        return out
    i = draw(st.integers(0, len(doc) - 1))
    if draw(st.integers(0, 5)) == 0:
        return doc[:i]
    return doc[:i] + [draw(mutated(doc[i], depth + 1))] + doc[i + 1:]


@pytest.fixture(scope="module")
def fuzz_root(tiny_lmo, tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz") / "lmo-like"
    shutil.copytree(tiny_lmo, root, ignore=shutil.ignore_patterns("train_pbr", "val", "models_eval"))
    (root / "val").symlink_to(root / "test")  # the same scene as a split whose targets come from its GT
    return root


def exercise_dataset(root: Path, models: bool) -> None:
    """Everything a run reads of a dataset, without the image decoding of every frame."""
    ds = BopDataset(root)
    split = ds.split("test")
    split.targets()
    ds.split("val").targets()
    for key in split.target_keys()[:2]:
        split.camera(*key)
        split.gt(*key)
        split.frame(*key)
    ds.obj_ids
    if models:
        ds.models()


DATASET_FILES = ["test/000001/scene_gt.json", "test/000001/scene_camera.json", "test/000001/scene_gt_info.json",
                 "test_targets_bop19.json", "models/models_info.json", "camera.json"]


@pytest.mark.parametrize("relpath", DATASET_FILES)
def test_dataset_reader_with_mutated_json(fuzz_root, relpath):
    path = fuzz_root / relpath
    original = path.read_text()
    doc = json.loads(original)

    @FUZZ
    @given(st.data())
    def check(data):
        mode = data.draw(st.integers(0, 9))
        if mode == 0:
            text = data.draw(st.binary(max_size=200)).decode("latin-1")
        elif mode == 1:
            text = json.dumps(data.draw(json_value))
        else:
            text = json.dumps(data.draw(mutated(doc)))
        path.write_text(text, encoding="latin-1")
        try:
            exercise_dataset(fuzz_root, models=relpath.startswith("models"))
        except PosekitError:
            pass

    try:
        check()
    finally:
        path.write_text(original)
    exercise_dataset(fuzz_root, models=False)  # restored: reads cleanly


def _rows_text(rng_rows):
    return "\n".join([HEADER] + [format_row(r) for r in rng_rows]) + "\n"


def _row(sid, im, obj, score, t):
    return ResultRow(sid, im, obj, score, np.eye(3), np.array(t, dtype=float), 0.5)


VALID = _rows_text([_row(1, 0, 1, 0.9, [1.5, -2, 700]), _row(1, 0, 2, 0.25, [0, 0, 650.25]),
                    _row(1, 3, 5, 1, [3, 4, 5])])
csv_chars = st.sampled_from(list(",. -\n0123456789e+naifNI\r\t#x") + ["1e999", "nan", "inf", ",,", "\ufeff"])


@st.composite
def damaged_csv(draw):
    text = list(VALID)
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(text)))
        op = draw(st.integers(0, 2))
        if op == 0 and i < len(text):
            del text[i]
        elif op == 1 and i < len(text):
            text[i] = draw(csv_chars)
        else:
            text.insert(i, draw(csv_chars))
    return "".join(text)


@FUZZ
@given(st.one_of(damaged_csv(), st.text(max_size=300), st.binary(max_size=300).map(lambda b: b.decode("latin-1"))))
def test_results_reader_raises_only_results_errors(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("csv") / "r.csv"
    path.write_text(text, encoding="utf-8")
    try:
        rows = read_results(path)
    except PosekitError as exc:
        assert str(path) in str(exc)
        return
    assert all(np.isfinite(r.t).all() and np.isfinite(r.score) for r in rows)


@FUZZ
@given(st.binary(max_size=200), st.integers(0, 400))
def test_journal_recovery_keeps_complete_blocks_whatever_follows(tmp_path_factory, junk, cut):
    out = tmp_path_factory.mktemp("journal") / "r.csv"
    journal = ResultsJournal(out)
    good = [_row(1, 0, 1, 0.9, [1, 2, 3]), _row(1, 0, 2, 0.5, [4, 5, 6])]
    journal.append((1, 0), good)
    journal.append((1, 1), [])
    clean = journal.path.read_bytes()
    journal.path.write_bytes(clean + (VALID.encode() + junk)[:cut])
    rows, done = journal.recover()
    assert {(1, 0), (1, 1)} <= done and rows[:2] == good
    assert journal.path.read_bytes().startswith(clean)
    assert journal.recover() == (rows, done)  # recovery is idempotent


toml_chars = st.sampled_from(list('[]=."\'#{},\n \t') + ["defaults", "datasets", "detector", "pose", "verifier",
                                                        "params", "candidates", "pinned", "true", "1", "oracle",
                                                        "ppf-masked", "lmo", "[[", "]]", '"""'])
reg_keys = st.sampled_from(["defaults", "datasets", "lmo", "detector", "pose", "verifier", "params", "trainset",
                            "pinned", "candidates", "provenance", "map50", "ref_stride", "x"])
reg_values = st.recursive(
    st.one_of(st.sampled_from(["oracle", "ppf-masked", "ppf-full", "none", "maskrcnn", "nope"]), st.booleans(),
              st.integers(-5, 5), st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=5)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(reg_keys, inner, max_size=4)),
    max_leaves=15)


@FUZZ
@given(st.one_of(st.lists(toml_chars, max_size=60).map("".join),
                 st.dictionaries(reg_keys, reg_values, max_size=4).map(tomlkit.dumps),
                 st.text(max_size=200)))
def test_registry_parsing_raises_only_registry_errors(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("reg") / "registry.toml"
    path.write_text(text, encoding="utf-8")
    try:
        reg = Registry.load(path)
        for name in reg.datasets + ["other"]:
            reg.combination_for(name)
    except PosekitError as exc:
        assert str(path) in str(exc)


DET = {"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.9, "bbox": [1, 2, 3, 4],
       "segmentation": {"size": [4, 5], "counts": [3, 4, 13]}, "time": 0.1}


@FUZZ
@given(st.one_of(mutated([DET, DET]), json_value, st.text(alphabet=string.printable, max_size=100)))
def test_detections_reader_raises_only_posekit_errors(tmp_path_factory, doc):
    path = tmp_path_factory.mktemp("det") / "dets.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    try:
        dets, _ = read_detections(path)
    except PosekitError as exc:
        assert str(path) in str(exc)
        return
    assert all(d.mask.ndim == 2 for ds in dets.values() for d in ds)


# -- the journal header: whatever the first line, a resume passes only with the same provenance ------------
PROV = {"posekit_version": "0.1.0", "dataset": "/data/lmo", "split": "test", "detector": "oracle",
        "pose": "ppf-masked", "verifier": "none",
        "params": {"detector": {"min_visib_fract": 0.0}, "pose": {"icp": True, "sample_step": 0.05}, "verifier": {}}}


@FUZZ
@given(st.one_of(mutated(PROV).map(lambda d: "#posekit-run " + json.dumps(d)),
                 st.text(max_size=120).map(lambda t: "#posekit-run " + t),
                 st.text(max_size=120), st.binary(max_size=120).map(lambda b: b.decode("latin-1"))))
# found by the fuzzer: a header without the empty verifier parameters passed as the same provenance
@example("#posekit-run " + json.dumps({**PROV, "params": {k: v for k, v in PROV["params"].items() if k != "verifier"}}))
def test_journal_header_is_checked_or_refused_naming_the_file(tmp_path_factory, first):
    from posekit.journal import ResumeError

    out = tmp_path_factory.mktemp("header") / "r.csv"
    journal = ResultsJournal(out)
    first = first.replace("\n", " ").replace("\r", " ")
    journal.path.write_bytes(first.encode("utf-8", errors="surrogatepass") + b"\n")
    journal.append((1, 0), [_row(1, 0, 1, 0.9, [1, 2, 3])])
    try:
        journal.check_resumable(PROV)
    except ResumeError as exc:
        assert str(journal.path) in str(exc) and "\n" not in str(exc)
        return
    assert json.loads(first.split(" ", 1)[1]) == PROV  # passes only with exactly this provenance
    rows, done = journal.recover()
    assert done == {(1, 0)} and len(rows) == 1


# -- --param values through the CLI: parsed by the declaration, or one line naming the parameter ------------
PARAM_KEYS = ["pose.icp", "pose.sample_step", "pose.ref_stride", "pose.device", "pose.min_score",
              "detector.min_visib_fract"]
param_values = st.one_of(st.text(max_size=12), st.integers(-10**6, 10**6).map(str),
                         st.floats(allow_nan=True, allow_infinity=True).map(repr),
                         st.sampled_from(["true", "False", "maybe", "0", "1", "-1", "1e999", "nan", "cpu", "cuda:0",
                                          "cuda:x", '"0.5"', " 0.2 ", "", "0x10", "1_000"]))


@pytest.fixture(scope="module")
def empty_registry_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("reg") / "registry.toml"
    path.write_text("")
    return path


@FUZZ
@given(st.sampled_from(PARAM_KEYS), param_values)
def test_param_values_through_the_cli(tiny_lmo, empty_registry_file, capsys, key, value):
    from posekit.cli import main
    from posekit.manager import get_record
    from posekit.runner import RunSummary

    if "\x00" in value:
        value = value.replace("\x00", "")
    seen = {}

    def stub(dataset, split, pipeline, out, **kwargs):
        seen["pipeline"] = pipeline
        return RunSummary(out=Path(out))

    kind, name = key.split(".")
    argv = ["run", "--dataset", str(tiny_lmo), "--registry", str(empty_registry_file), "--detector", "oracle",
            "--pose", "ppf-masked", "--param", f"{key}={value}", "--out", str(tiny_lmo.parent / "never.csv")]
    capsys.readouterr()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("posekit.runner.run_split", stub)
        try:
            main(argv)
            code = 0
        except SystemExit as exc:
            code = exc.code
    err = capsys.readouterr().err
    spec = get_record(kind, {"pose": "ppf-masked", "detector": "oracle"}[kind]).params[name]
    try:
        expected = spec.parse(value)
    except PosekitError:
        expected = None
    if expected is None:
        assert code == 2 and "Traceback" not in err
        lines = [line for line in err.splitlines() if line.strip()]
        assert lines[-1].startswith("error: ") and f"parameter {name}=" in lines[-1]
        return
    assert code == 0, err
    got = seen["pipeline"].plugins[kind].params[name]
    assert got == expected and type(got) is type(expected)
