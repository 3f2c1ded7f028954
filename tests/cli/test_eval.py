"""``posekit eval`` prints the table and writes the JSON with exactly the documented keys."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from posekit.cli import cli, main
from posekit.results import ResultRow, write_results
from posekit.testing import box_model
from posekit.types import Pose

from tests.metrics._data import build_dataset, rot

POSES = [Pose(rot([1, 1, 0], 30), np.array([-40.0, 10.0, 600.0])),
         Pose(rot([0, 1, 0], 60), np.array([50.0, -10.0, 650.0]))]


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    images = [[(1, POSES[0])], [(1, POSES[1])]]
    return build_dataset(tmp_path_factory.mktemp("cli") / "tiny", {1: box_model(1).mesh}, images)


def test_eval_table_and_json(ds, tmp_path):
    # Image 0 exact, image 1 far off: AR 0.5.
    rows = [ResultRow(1, 0, 1, 0.9, POSES[0].R, POSES[0].t, 0.25),
            ResultRow(1, 1, 1, 0.9, np.eye(3), np.array([500.0, 0, 2000]), 0.75)]
    csv = tmp_path / "mine_tiny-test.csv"
    write_results(csv, rows)
    out = tmp_path / "scores.json"
    res = CliRunner().invoke(cli, ["eval", "--dataset", str(ds.root), "--split", "test", "--results", str(csv),
                                   "--json", str(out), "--per-object"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    lines = [line.split() for line in res.stdout.strip().splitlines()]
    assert ["AR", "0.5000"] in lines and ["AR_MSSD", "0.5000"] in lines and ["AR_VSD", "0.5000"] in lines
    assert ["time", "/", "image", "0.500", "s"] in lines and ["AR", "obj", "1", "0.5000"] in lines
    data = json.loads(out.read_text())
    assert set(data) == {"ar", "ar_vsd", "ar_mssd", "ar_mspd", "time_per_image", "n_targets", "n_estimates"}
    assert data["ar"] == pytest.approx(0.5) and data["time_per_image"] == pytest.approx(0.5)
    assert (data["n_targets"], data["n_estimates"]) == (2, 2)


def test_bad_results_file_is_one_line_error(ds, tmp_path, capsys):
    csv = tmp_path / "bad_tiny-test.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.5,1 0 0,0 0 1,1\n")
    with pytest.raises(SystemExit) as info:
        main(["eval", "--dataset", str(ds.root), "--results", str(csv), "--quiet"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "line 2" in err and "Traceback" not in err
