"""posekit.fileio: atomic writes and JSON errors."""
import os

import pytest

from posekit.errors import DatasetError, ResultsError
from posekit.fileio import atomic_write, load_json


def test_atomic_write_text_bytes_and_callable(tmp_path):
    target = tmp_path / "sub" / "a.txt"
    atomic_write(target, "one\n")
    assert target.read_text() == "one\n"
    atomic_write(target, b"\x00\x01")
    assert target.read_bytes() == b"\x00\x01"
    atomic_write(target, lambda fh: fh.write("x,y\n"))
    assert target.read_text() == "x,y\n"
    assert [p.name for p in target.parent.iterdir()] == ["a.txt"]  # no temporary file left


def test_atomic_write_follows_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        atomic_write(tmp_path / "r.csv", "h\n")
    finally:
        os.umask(old)
    assert (tmp_path / "r.csv").stat().st_mode & 0o777 == 0o644


def test_a_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "keep.txt"
    target.write_text("old")

    def boom(fh):
        fh.write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(target, boom)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_load_json_names_file_and_line(tmp_path):
    good = tmp_path / "g.json"
    good.write_text('{"a": [1, 2]}')
    assert load_json(good) == {"a": [1, 2]}
    bad = tmp_path / "b.json"
    bad.write_text('{\n  "a": 1,\n  oops\n}')
    with pytest.raises(DatasetError, match=r"b.json, line 3, column 3: malformed JSON"):
        load_json(bad)
    with pytest.raises(ResultsError, match=r"missing.json: detections file not found"):
        load_json(tmp_path / "missing.json", "detections file", ResultsError)
