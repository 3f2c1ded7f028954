"""Results CSV: exact round trip, BOP's text form, validation that names the line."""
import math

import numpy as np
import pytest

from posekit.datasets import rotation_about_axis
from posekit.errors import ResultsError
from posekit.results import (
    HEADER,
    ResultRow,
    format_row,
    parse_results_filename,
    read_results,
    results_filename,
    write_results,
)
from posekit.types import Pose, PoseHypothesis


def row(scene=1, im=2, obj=3, score=0.5, R=None, t=(1.5, -2.25, 700.0), time=0.25):
    R = np.eye(3) if R is None else R
    return ResultRow(scene, im, obj, score, R, np.array(t), time)


def test_format_row_is_bop_text():
    assert format_row(row()) == "1,2,3,0.5,1 0 0 0 1 0 0 0 1,1.5 -2.25 700,0.25"
    assert format_row(row(time=-1)).endswith(",-1")


def test_round_trip_is_exact(tmp_path):
    R = rotation_about_axis(0.7, [0.3, -0.5, 0.8])[0]
    rows = [row(R=R, t=(0.1, 1 / 3, 912.123456789), score=1 / 7, time=0.123456789),
            row(im=3, obj=1, score=0.9, time=-1)]
    path = tmp_path / "m_ds-test.csv"
    write_results(path, rows)
    assert path.read_text().splitlines()[0] == HEADER
    back = read_results(path)
    assert back == rows  # bit-exact floats
    assert back[0].R.flags.writeable is False
    assert not list(tmp_path.glob(".*.tmp"))  # the temp file was renamed


def test_reads_a_file_written_by_hand_without_header(tmp_path):
    path = tmp_path / "x_ds-test.csv"
    path.write_text("48,1,5,0.9,1 0 0 0 1 0 0 0 1,10 20 800,0.6\n\n48,1,6,0.8,0 -1 0 1 0 0 0 0 1,0 0 500,0.6\n")
    rows = read_results(path)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in rows] == [(48, 1, 5), (48, 1, 6)]
    np.testing.assert_array_equal(rows[1].R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert rows[0].t.tolist() == [10.0, 20.0, 800.0] and rows[0].time == 0.6


@pytest.mark.parametrize("line, message", [
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 2 3", "7 comma-separated"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0,1 2 3,0.1", "R needs 9"),
    ("1,2,3,0.5,2 0 0 0 1 0 0 0 1,1 2 3,0.1", "not a rotation"),
    ("1,2,3,0.5,-1 0 0 0 1 0 0 0 1,1 2 3,0.1", "not a rotation"),  # det -1
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 nan 3,0.1", "t must be finite"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 x 3,0.1", "not a number"),
    ("1,b,3,0.5,1 0 0 0 1 0 0 0 1,1 2 3,0.1", "im_id must be an integer"),
    ("1,2,3,inf,1 0 0 0 1 0 0 0 1,1 2 3,0.1", "finite"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,1 2 3,-3", "time must be"),
])
def test_validation_names_file_and_line(tmp_path, line, message):
    path = tmp_path / "m_ds-test.csv"
    path.write_text(HEADER + "\n" + format_row(row()) + "\n" + line + "\n")
    with pytest.raises(ResultsError, match=message) as info:
        read_results(path)
    assert f"{path}, line 3:" in str(info.value)


def test_inconsistent_time_of_one_image(tmp_path):
    path = tmp_path / "m_ds-test.csv"
    write_results(path, [row(time=0.5), row(obj=4, time=0.5004), row(obj=5, time=0.7)])
    with pytest.raises(ResultsError, match=r"line 4: time 0.7 differs from 0.5 on line 2"):
        read_results(path)
    write_results(path, [row(time=0.5), row(im=9, time=0.7)])  # other image: fine
    assert len(read_results(path)) == 2


def test_missing_file(tmp_path):
    with pytest.raises(ResultsError, match="not found"):
        read_results(tmp_path / "nope.csv")


def test_bop_precision_rotation_is_accepted(tmp_path):
    R = [0.0963063, 0.99404401, 0.0510079, 0.57332098, -0.0135081, -0.81922001, -0.81365103, 0.10814, -0.57120699]
    path = tmp_path / "m_ds-test.csv"
    path.write_text(f"1,1,1,1,{' '.join(map(str, R))},0 0 1,1\n")
    assert math.isclose(read_results(path)[0].R[0, 1], 0.99404401)


def test_filename():
    assert results_filename("hybrid", "lmo", "test") == "hybrid_lmo-test.csv"
    assert parse_results_filename("dir/hybrid_tudl-test.csv") == ("hybrid", "tudl", "test")
    with pytest.raises(ResultsError, match="no '_'"):
        results_filename("my_method", "lmo", "test")
    with pytest.raises(ResultsError):
        parse_results_filename("nounderscore.csv")


def test_from_hypothesis():
    pose = Pose(rotation_about_axis(0.3, [0, 0, 1])[0], np.array([1.0, 2.0, 3.0]))
    r = ResultRow.from_hypothesis(4, 5, PoseHypothesis(7, pose, 0.25), time=1.5)
    assert (r.scene_id, r.im_id, r.obj_id, r.score, r.time) == (4, 5, 7, 0.25, 1.5)
    np.testing.assert_array_equal(r.R, pose.R)
    assert r.pose.translation_error(pose) == 0.0
