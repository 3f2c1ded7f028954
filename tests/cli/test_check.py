"""``posekit check``: the figures of a good dataset, and every problem of a bad one, each naming its file."""
import json
import shutil
from dataclasses import replace

import numpy as np

from posekit.cli import main
from posekit.datasets.ply import read_mesh, write_ply


def _check(root, capsys, *args):
    """(exit code, stdout, stderr) of `posekit check`."""
    try:
        main(["check", "--dataset", str(root), *args])
        code = 0
    except SystemExit as exit_:
        code = exit_.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_a_good_dataset_shows_what_was_compared(tiny_lmo, capsys):
    code, out, err = _check(tiny_lmo, capsys, "--split", "test")
    assert code == 0 and not err
    lines = out.splitlines()
    assert lines[0].startswith("ok: models: ") and "objects, diameters" in lines[0]
    test = next(line for line in lines if line.startswith("ok: test: "))
    depth = float(test.split("depth ")[1].split("x the ground truth")[0])
    size = float(test.split("meshes ")[1].split("x their bbox_obj")[0])
    assert 0.8 < depth <= 1.0 and 0.95 < size < 1.05  # occluded points make depth a little nearer
    assert lines[-1].endswith("no problem found")


def test_every_problem_is_listed_once_naming_its_file(tiny_lmo, tmp_path, capsys):
    root = tmp_path / "bad"
    shutil.copytree(tiny_lmo, root)
    path = root / "models" / "obj_000002.ply"
    mesh = read_mesh(path)
    write_ply(path, replace(mesh, faces=mesh.faces[:, ::-1].copy()))  # inside out
    for cameras in sorted((root / "test").glob("*/scene_camera.json")):
        data = json.loads(cameras.read_text())
        for entry in data.values():
            entry["cam_K"] = np.asarray(entry["cam_K"]).reshape(3, 3).T.ravel().tolist()
        cameras.write_text(json.dumps(data))
    code, out, err = _check(root, capsys)
    problems = [line for line in err.splitlines() if line.startswith("problem: ")]
    assert code == 2 and err.splitlines()[-1].startswith(f"error: {len(problems)} problems in ")
    assert any("models/obj_000002.ply: object 2's mesh is inside out" in p for p in problems)
    transposed = [p for p in problems if "test/000001/scene_camera.json" in p and "it looks transposed" in p]
    assert len(transposed) == 1 and "more images like it" in transposed[0]
    assert "ok: val: " in out  # the other splits are checked all the same


def test_a_tless_layout_is_checked_run_and_evaluated_from_its_cad_models(tiny_lmo, tmp_path, capsys):
    """T-LESS's download has models_cad/, models_reconst/ and models_eval/ but no models/: every command
    reads the CAD models, as bop_toolkit does; the results are those of the same meshes in models/."""
    from tests._helpers import empty_registry

    root = tmp_path / "tless-layout"
    shutil.copytree(tiny_lmo, root)
    shutil.copytree(root / "models", root / "models_reconst")
    (root / "models").rename(root / "models_cad")
    code, out, err = _check(root, capsys, "--split", "test")
    assert code == 0 and not err and out.splitlines()[0].startswith("ok: models_cad: ")
    rows = {}
    for name, data in (("tless", root), ("lmo", tiny_lmo)):
        out_csv = tmp_path / f"{name}.csv"
        main(["run", "--dataset", str(data), "--registry", empty_registry(tmp_path), "--detector", "oracle",
              "--limit", "1", "--out", str(out_csv), "--quiet"])
        rows[name] = [line.split(",")[:-1] for line in out_csv.read_text().splitlines()]  # without the time
    assert len(rows["tless"]) > 1 and rows["tless"] == rows["lmo"]
    capsys.readouterr()
    main(["eval", "--dataset", str(root), "--split", "test", "--results", str(tmp_path / "tless.csv"), "--quiet"])
    assert "AR" in capsys.readouterr().out


def test_images_of_another_size_than_their_camera_file_are_one_problem_and_refuse_a_run(tiny_lmo, tmp_path, capsys):
    """A sensor's camera file that does not give its split's image size: `check` says so once per split
    (naming the file), and a run stops before its first image instead of skipping every one."""
    from tests._helpers import empty_registry

    root = tmp_path / "sized"
    shutil.copytree(tiny_lmo, root)
    (root / "test").rename(root / "test_kinect")
    cam = json.loads((root / "camera.json").read_text())
    (root / "camera_kinect.json").write_text(json.dumps({**cam, "width": 1920, "height": 1080}))
    code, out, err = _check(root, capsys, "--split", "test_kinect")
    problems = [line for line in err.splitlines() if line.startswith("problem: ")]
    assert code == 2 and len(problems) == 1
    assert "test_kinect/000001: image 0: rgb is 320x240, camera says 1920x1080" in problems[0]
    assert "camera_kinect.json gives the image size of test_kinect/" in problems[0]
    try:
        main(["run", "--dataset", str(root), "--split", "test", "--registry", empty_registry(tmp_path),
              "--detector", "oracle", "--out", str(tmp_path / "r.csv"), "--quiet"])
        code = 0
    except SystemExit as exit_:
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2 and "depth is 320x240, camera says 1920x1080 (camera_kinect.json" in err
    assert not (tmp_path / "r.csv").exists()
