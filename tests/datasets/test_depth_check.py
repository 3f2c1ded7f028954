"""Inputs that gave no poses without a word are refused before a run (BopSplit.check_depth_scale, the readers).

A scene_camera.json without depth_scale (read as 1) on depth stored in 0.1 mm gave "0 rows" from
`posekit run`, and AR 0 from eval, with no word of why. So did a transposed cam_K, a cam_K of another
image size, meshes and models_info.json both in metres, 8-bit depth, and an inside-out mesh.
"""
import json
import shutil

import numpy as np
import pytest

from posekit.cli import main
from posekit.datasets import BopDataset
from posekit.datasets.ply import read_mesh, read_vertices, write_ply
from posekit.errors import DatasetError
from posekit.testing import box_model


def _copy(tiny_lmo, tmp_path):
    root = tmp_path / "lmo-like"
    shutil.copytree(tiny_lmo, root, ignore=shutil.ignore_patterns("train_pbr", "val"))
    return root


def _edit(root, name, edit):
    for path in sorted((root / "test").glob(f"*/{name}")):
        data = json.loads(path.read_text())
        for entry in data.values():
            edit(entry)
        path.write_text(json.dumps(data))


def _scale_depth(root, depth_scale):
    def edit(entry):
        entry["depth_scale"] = depth_scale
    _edit(root, "scene_camera.json", edit)


def _refused_run(root, tmp_path, capsys):
    """`posekit run` on ``root``: it must stop with exit code 2 before writing results; its stderr."""
    out = tmp_path / "res.csv"
    with pytest.raises(SystemExit) as exit_:
        main(["run", "--dataset", str(root), "--detector", "oracle", "--pose", "ppf-masked", "--out", str(out),
              "--quiet"])
    assert exit_.value.code == 2 and not out.exists()
    return capsys.readouterr().err


def test_the_generators_depth_agrees_with_its_ground_truth(tiny_lmo):
    """The depth at every GT object's visible pixels is its rendered distance, by an independent route: the
    GT mask's pixels against the pose's depth (the mesh's closest and farthest points bound it)."""
    split = BopDataset(tiny_lmo).split("test")
    split.check_depth_scale()
    models = split.models
    for sid, im in split.target_keys():
        frame = split.frame(sid, im)
        for g in split.gt(sid, im):
            z = (models[g.obj_id].mesh.vertices @ g.pose.R.T + g.pose.t)[:, 2]
            d = frame.depth[split.mask(sid, im, g.gt_index) & (frame.depth > 0)]
            if len(d) > 20:
                assert z.min() - 5 <= np.median(d) <= z.max() + 5


@pytest.mark.parametrize("depth_scale, factor", [(1.0, 10), (0.01, 0.1)])
def test_a_wrong_depth_scale_is_an_error_naming_the_file_and_the_value(tiny_lmo, tmp_path, depth_scale, factor):
    root = _copy(tiny_lmo, tmp_path)
    _scale_depth(root, depth_scale)  # the generator wrote 0.1 mm per unit
    with pytest.raises(DatasetError) as err:
        BopDataset(root).split("test").check_depth_scale()
    message = str(err.value)
    assert "test/000001/scene_camera.json" in message
    assert f"with depth_scale {depth_scale:g} the depth" in message
    ratio = float(message.split("objects is ")[1].split("x ")[0])
    assert 0.8 * factor < ratio < 1.05 * factor  # a little below: occluded and back-facing points
    assert '"depth_scale": 0.1 for every image' in message


def test_depth_half_a_unit_off_is_not_refused(tiny_lmo, tmp_path):
    root = _copy(tiny_lmo, tmp_path)
    _scale_depth(root, 0.15)  # 1.5x: not a unit, and within the tolerance
    BopDataset(root).split("test").check_depth_scale()


def test_ground_truth_in_metres_is_refused(tiny_lmo, tmp_path):
    root = _copy(tiny_lmo, tmp_path)

    def to_metres(entries):
        for inst in entries:
            inst["cam_t_m2c"] = [v / 1000 for v in inst["cam_t_m2c"]]
    _edit(root, "scene_gt.json", to_metres)
    with pytest.raises(DatasetError, match=r"scene_camera.json: .*(cam_t_m2c|project into the image)"):
        BopDataset(root).split("test").check_depth_scale()


def test_a_wrong_cam_K_is_refused(tiny_lmo, tmp_path):
    root = _copy(tiny_lmo, tmp_path)

    def shift(entry):
        entry["cam_K"][2] += 5000  # cx far outside the image
    _edit(root, "scene_camera.json", shift)
    with pytest.raises(DatasetError, match=r"scene_camera.json, line \d+: image 0: cam_K's principal point \(cx "
                                           r"5\d{3}(\.\d+)?, cy [\d.]+\) lies outside the 320x240 image"):
        BopDataset(root).split("test").check_depth_scale()


def test_a_transposed_cam_K_is_refused_before_any_image(tiny_lmo, tmp_path, capsys):
    root = _copy(tiny_lmo, tmp_path)

    def transpose(entry):
        entry["cam_K"] = np.asarray(entry["cam_K"]).reshape(3, 3).T.ravel().tolist()
    _edit(root, "scene_camera.json", transpose)
    err = _refused_run(root, tmp_path, capsys)
    assert "cam_K must be [fx, 0, cx, 0, fy, cy, 0, 0, 1] row by row" in err
    assert "(it looks transposed: list K row by row)" in err


def test_one_image_with_a_bad_cam_K_is_a_skipped_image(tiny_lmo, tmp_path):
    root = _copy(tiny_lmo, tmp_path)
    split = BopDataset(root).split("test")
    sid, im = split.target_keys()[0]
    path = root / "test" / f"{sid:06d}" / "scene_camera.json"
    data = json.loads(path.read_text())
    data[str(im)]["cam_K"][1] = 40.0  # a skew
    path.write_text(json.dumps(data))
    split = BopDataset(root).split("test")
    split.check_depth_scale()  # the other images have a good camera
    with pytest.raises(DatasetError, match=r"cam_K has a skew of 40 .*posekit's camera model has none"):
        split.frame(sid, im)


def _scale_models(root, factor):
    """The meshes and models_info.json in another unit, consistently (every other check passes)."""
    from dataclasses import replace

    for folder in ("models", "models_eval"):
        info_path = root / folder / "models_info.json"
        if not info_path.exists():
            continue
        info = json.loads(info_path.read_text())
        for entry in info.values():
            for key in list(entry):
                if key == "diameter" or key.startswith(("min_", "size_")):
                    entry[key] *= factor
        info_path.write_text(json.dumps(info))
        for ply in sorted((root / folder).glob("obj_*.ply")):
            mesh = read_mesh(ply)
            write_ply(ply, replace(mesh, vertices=(mesh.vertices * factor).astype(mesh.vertices.dtype)))


@pytest.mark.parametrize("factor, unit, scale", [(0.001, "metres", "1000"), (0.1, "centimetres", "10")])
def test_meshes_in_another_unit_are_refused(tiny_lmo, tmp_path, factor, unit, scale):
    root = _copy(tiny_lmo, tmp_path)
    _scale_models(root, factor)
    with pytest.raises(DatasetError) as err:
        BopDataset(root).split("test").check_depth_scale()
    message = str(err.value)
    assert "scene_gt_info.json (bbox_obj; median of" in message
    size = float(message.split(" are ")[1].split("x the size")[0])
    assert 0.9 * factor < size < 1.1 * factor
    assert f"the meshes look like they are in {unit}" in message and f"models_info.json's sizes by {scale}" in message


def test_a_cam_K_of_half_the_image_size_is_refused(tiny_lmo, tmp_path):
    root = _copy(tiny_lmo, tmp_path)

    def halve(entry):
        K = np.asarray(entry["cam_K"]).reshape(3, 3)
        K[:2] /= 2  # the principal point stays inside the image
        entry["cam_K"] = K.ravel().tolist()
    _edit(root, "scene_camera.json", halve)
    with pytest.raises(DatasetError, match=r"(are 0\.[45]\d*x the size of their boxes .*check cam_K|"
                                           r"the depth at the ground-truth objects)"):
        BopDataset(root).split("test").check_depth_scale()


def test_boxes_elsewhere_than_the_projections_are_refused(tiny_lmo, tmp_path):
    root = _copy(tiny_lmo, tmp_path)

    def shift(entries):
        for inst in entries:
            inst["bbox_obj"][0] += inst["bbox_obj"][2]  # one box width to the right
    _edit(root, "scene_gt_info.json", shift)
    with pytest.raises(DatasetError, match=r"lie \d\.\d\d box sizes away from their boxes in .*scene_gt_info.json"):
        BopDataset(root).split("test").check_depth_scale()


def test_the_box_check_agrees_with_the_generator_and_needs_scene_gt_info(tiny_lmo, tmp_path):
    from posekit.datasets.bop import _box_agreement, _recorded_box

    split = BopDataset(tiny_lmo).split("test")
    agreements = []
    for sid, im in split.target_keys():
        cam, _ = split.camera(sid, im)
        infos = split._scene(sid).gt_info_json.get(im, [])
        for g in split.gt(sid, im):
            box = _recorded_box(infos, g.gt_index, cam)
            if box is not None:
                v = split.models[g.obj_id].mesh.vertices.astype(np.float64)
                agreements.append(_box_agreement(cam.project(g.pose.apply(v)), box))
    size, offset = np.asarray(agreements).T
    assert len(size) >= 3 and np.all(np.abs(size - 1) < 0.1) and np.all(offset < 0.05)
    # by hand: bop_toolkit's box of pixels 5..14 x 7..26 is (5, 7, 9, 19), centre (9.5, 16.5)
    uv = np.array([[5.0, 7.0], [14.0, 26.0], [8.0, 20.0]])
    assert _box_agreement(uv, (5, 7, 9, 19)) == (1.0, 0.0)
    assert _box_agreement(uv + [9, 0], (5, 7, 9, 19))[1] == pytest.approx(9 / np.sqrt(9 * 19))
    assert _box_agreement(uv * [0.5, 2.0], (5, 7, 9, 19))[0] == pytest.approx(1.0)  # half as wide, twice as tall
    root = _copy(tiny_lmo, tmp_path)
    _scale_models(root, 0.001)
    for path in (root / "test").glob("*/scene_gt_info.json"):
        path.unlink()
    BopDataset(root).split("test").check_depth_scale()  # nothing recorded to compare with: not checked


def test_unreadable_images_and_splits_without_ground_truth_are_passed_over(tiny_lmo, tmp_path):
    root = _copy(tiny_lmo, tmp_path)
    split = BopDataset(root).split("test")
    first = split.target_keys()[0]
    split.image_file(*first).unlink()  # a run reports this image as skipped itself
    _scale_depth(root, 1.0)
    with pytest.raises(DatasetError, match=r"in images 1/[1-9]"):
        BopDataset(root).split("test").check_depth_scale()
    for path in (root / "test").glob("*/scene_gt.json"):
        path.write_text("{}")
    BopDataset(root).split("test").check_depth_scale()  # nothing to compare with: not checked


def test_posekit_run_refuses_before_any_image(tiny_lmo, tmp_path, capsys):
    root = _copy(tiny_lmo, tmp_path)
    _scale_depth(root, 1.0)
    err = _refused_run(root, tmp_path, capsys)
    assert "depth_scale 1 the depth at the ground-truth objects is" in err


@pytest.mark.parametrize("textured", [False, True])
def test_read_vertices_reads_the_files_vertices_without_trimesh(tmp_path, textured):
    mesh = box_model(1, (40.0, 30.0, 20.0)).mesh
    if textured:
        from dataclasses import replace

        n = len(mesh.vertices)
        mesh = replace(mesh, uv=np.linspace(0, 1, 2 * n, dtype=np.float32).reshape(n, 2),
                       texture=np.zeros((4, 4, 3), np.uint8))
    path = tmp_path / "obj_000001.ply"
    write_ply(path, mesh)
    v = read_vertices(path)
    assert v.dtype == np.float32 and np.array_equal(v, mesh.vertices.astype(np.float32))
    ascii_ply = tmp_path / "ascii.ply"
    ascii_ply.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                         "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                         "0 0 0\n1 0 0\n0 2 0\n3 0 1 2\n")
    assert np.array_equal(read_vertices(ascii_ply), read_mesh(ascii_ply).vertices)
    truncated = tmp_path / "cut.ply"
    truncated.write_bytes(path.read_bytes()[:-len(mesh.faces) * 13 - 20])
    with pytest.raises(DatasetError, match=r"cut.ply: file ends after \d+ of its \d+ vertices"):
        read_vertices(truncated)


def test_8_bit_depth_is_refused_naming_the_file(tiny_lmo, tmp_path, capsys):
    import cv2

    root = _copy(tiny_lmo, tmp_path)
    for path in sorted((root / "test").glob("*/depth/*.png")):
        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), np.clip(depth // 64, 0, 255).astype(np.uint8))  # a picture of the depth
    err = _refused_run(root, tmp_path, capsys)
    assert "test/000001/depth/000000.png: depth is an 8-bit image; it must be the sensor's 16-bit depth" in err


def test_posekit_run_refuses_an_inside_out_mesh(tiny_lmo, tmp_path, capsys):
    from dataclasses import replace

    root = _copy(tiny_lmo, tmp_path)
    for folder in ("models", "models_eval"):
        for path in sorted((root / folder).glob("obj_000002.ply")):
            mesh = read_mesh(path)
            write_ply(path, replace(mesh, faces=mesh.faces[:, ::-1].copy()))
    err = _refused_run(root, tmp_path, capsys)
    assert "models/obj_000002.ply: object 2's mesh is inside out" in err
