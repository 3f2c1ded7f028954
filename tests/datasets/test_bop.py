"""The BOP reader on a tiny folder written by hand (not by posekit's writer), and the writer round trip."""
import json
import math

import cv2
import numpy as np
import pytest

from posekit.datasets import BopDataset, Target, symmetry_transforms
from posekit.datasets.ply import read_mesh, write_ply
from posekit.datasets.writer import BopWriter, GtWrite
from posekit.geometry import mesh_diameter
from posekit.errors import DatasetError
from posekit.testing import box_model
from posekit.types import CameraIntrinsics, Pose

PLY_ASCII = """ply
format ascii 1.0
element vertex 4
property float x
property float y
property float z
property uchar red
property uchar green
property uchar blue
element face 2
property list uchar int vertex_indices
end_header
0 0 0 255 0 0
100 0 0 0 255 0
0 100 0 0 0 255
0 0 100 10 20 30
3 0 1 2
3 0 2 3
"""

# A real GT rotation with BOP's precision (orthonormal to ~1e-3): lmo scene 2, image 0, object 1.
R_BOP = [0.0963063, 0.99404401, 0.0510079, 0.57332098, -0.0135081, -0.81922001, -0.81365103, 0.10814, -0.57120699]


def handmade(root, rgb_ext=".png", folder="rgb", split="test"):
    (root / "models").mkdir(parents=True)
    (root / "models" / "obj_000001.ply").write_text(PLY_ASCII)
    (root / "models" / "models_info.json").write_text(json.dumps({
        "1": {"diameter": 141.42, "min_x": 0, "min_y": 0, "min_z": 0, "size_x": 100, "size_y": 100, "size_z": 100,
              "symmetries_discrete": [[-1, 0, 0, 100, 0, -1, 0, 100, 0, 0, 1, 0, 0, 0, 0, 1]]}}))
    scene = root / split / "000002"
    for sub in (folder, "depth", "mask_visib", "mask"):
        (scene / sub).mkdir(parents=True)
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 2] = 200  # red in BGR order on disk
    cv2.imwrite(str(scene / folder / f"000007{rgb_ext}"), rgb if folder == "rgb" else rgb[..., 2])
    depth = np.full((4, 6), 5000, np.uint16)
    depth[0, 0] = 0
    cv2.imwrite(str(scene / "depth" / "000007.png"), depth)
    mask = np.zeros((4, 6), np.uint8)
    mask[1:3, 2:5] = 255
    cv2.imwrite(str(scene / "mask_visib" / "000007_000000.png"), mask)
    (scene / "scene_camera.json").write_text(json.dumps(
        {"7": {"cam_K": [500.0, 0, 3.0, 0, 500.0, 2.0, 0, 0, 1], "depth_scale": 0.1}}))
    (scene / "scene_gt.json").write_text(json.dumps(
        {"7": [{"cam_R_m2c": R_BOP, "cam_t_m2c": [10.0, -5.0, 800.0], "obj_id": 1}]}))
    (scene / "scene_gt_info.json").write_text(json.dumps(
        {"7": [{"bbox_visib": [2, 1, 3, 2], "visib_fract": 0.003}]}))
    (root / "test_targets_bop19.json").write_text(json.dumps(
        [{"im_id": 7, "inst_count": 1, "obj_id": 1, "scene_id": 2}]))
    return root


def test_handmade_folder_reads(tmp_path):
    ds = BopDataset(handmade(tmp_path / "tiny"))
    assert ds.name == "tiny" and ds.obj_ids == [1] and ds.splits == ["test"]
    split = ds.split("test")
    assert split.image_keys() == [(2, 7)]
    assert split.targets() == [Target(2, 7, 1, 1)]
    frame = split.frame(2, 7)
    assert frame.camera == CameraIntrinsics(500, 500, 3, 2, 6, 4)
    assert frame.rgb[0, 0].tolist() == [200, 0, 0]  # BGR on disk -> RGB
    assert frame.depth[1, 1] == pytest.approx(500.0) and frame.depth[0, 0] == 0  # 5000 * 0.1 mm
    (gt,) = split.gt(2, 7)
    assert gt.obj_id == 1 and gt.pose.t.tolist() == [10.0, -5.0, 800.0]
    assert gt.visib_fract == pytest.approx(0.003)  # nearly invisible objects are kept
    assert split.mask(2, 7, 0).sum() == 6
    model = ds.models()[1]
    assert model.diameter == pytest.approx(141.42)
    assert model.mesh.vertices.shape == (4, 3) and model.mesh.vertex_colors[1].tolist() == [0, 255, 0]
    assert len(model.symmetries) == 2 and model.geometric_symmetries is None


def test_jpg_and_gray_images(tmp_path):
    split = BopDataset(handmade(tmp_path / "a", rgb_ext=".jpg")).split("test")
    assert split.frame(2, 7).rgb.shape == (4, 6, 3)
    split = BopDataset(handmade(tmp_path / "b", folder="gray")).split("test")
    frame = split.frame(2, 7)
    assert (frame.rgb[..., 0] == frame.rgb[..., 1]).all() and frame.rgb[0, 0, 0] == 200


def test_typed_split_name(tmp_path):
    ds = BopDataset(handmade(tmp_path / "tless", split="test_primesense"))
    assert ds.split("test").path.name == "test_primesense"


@pytest.mark.parametrize("breakage, message", [
    (lambda r: (r / "models" / "models_info.json").write_text("{bad json"), r"models_info.json, line 1.*malformed JSON"),
    (lambda r: (r / "test" / "000002" / "depth" / "000007.png").unlink(), r"000007.png: image not found"),
    (lambda r: (r / "test" / "000002" / "depth" / "000007.png").write_bytes(b"not a png"), r"cannot decode"),
    (lambda r: (r / "test" / "000002" / "scene_camera.json").write_text('{"7": {}}'), r"scene_camera.json, line 1: no cam_K for image 7"),
])
def test_errors_name_the_file(tmp_path, breakage, message):
    root = handmade(tmp_path / "x")
    breakage(root)
    ds = BopDataset(root)
    with pytest.raises(DatasetError, match=message):
        ds.models()
        ds.split("test").frame(2, 7)


def test_missing_folders_are_clear(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        BopDataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no models/"):
        BopDataset(tmp_path / "empty")
    ds = BopDataset(handmade(tmp_path / "y"))
    with pytest.raises(DatasetError, match=r"no split 'val' \(splits here: test\)"):
        ds.split("val")


def test_continuous_symmetry_discretised_like_bop():
    syms = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}, 0.01)
    assert len(syms) == math.ceil(math.pi / 0.01) == 315
    assert np.allclose(syms[0], np.eye(4))
    angle = np.arctan2(syms[1, 1, 0], syms[1, 0, 0])
    assert angle == pytest.approx(2 * math.pi / 315)
    both = symmetry_transforms({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
                                "symmetries_discrete": [np.diag([1, -1, -1, 1]).ravel().tolist()]}, 0.01)
    assert len(both) == 630


def test_ply_roundtrip_with_texture(tmp_path):
    mesh = box_model(1).mesh
    write_ply(tmp_path / "obj_000001.ply", mesh)
    back = read_mesh(tmp_path / "obj_000001.ply")
    assert np.array_equal(back.vertices, mesh.vertices) and np.array_equal(back.faces, mesh.faces)
    assert np.array_equal(back.vertex_colors, mesh.vertex_colors)
    from posekit.types import Mesh

    uv = (mesh.vertices[:, :2] - mesh.vertices[:, :2].min(0)) / np.ptp(mesh.vertices[:, :2], axis=0)
    tex = np.random.default_rng(0).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    textured = Mesh(mesh.vertices, mesh.faces, uv=uv, texture=tex)
    write_ply(tmp_path / "obj_000002.ply", textured)
    back = read_mesh(tmp_path / "obj_000002.ply")
    assert np.allclose(back.uv, uv, atol=1e-6) and np.array_equal(back.texture, tex)


def test_writer_then_reader_gives_back_poses_and_images(tmp_path):
    root = tmp_path / "written"
    writer = BopWriter(root)
    model = box_model(3)
    info = writer.write_models({3: model.mesh}, {3: {"symmetries_discrete": [np.diag([-1, -1, 1, 1]).ravel().tolist()]}},
                               geometric_symmetries={3: {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}})
    assert info[3]["diameter"] == pytest.approx(mesh_diameter(model.mesh.vertices))
    cam = CameraIntrinsics(500, 500, 15.5, 11.5, 32, 24)
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    depth = np.round(rng.uniform(300, 900, (24, 32)), 1).astype(np.float32)
    depth[0, :5] = 0
    mask = np.zeros((24, 32), bool)
    mask[5:10, 5:20] = True
    vis = mask.copy()
    vis[5:10, 15:20] = False
    pose = Pose(np.asarray(R_BOP).reshape(3, 3), np.array([1.5, -2.25, 640.125]))
    with writer.scene("test", 4) as scene:
        scene.add_image(0, rgb, depth, cam, 0.1, [GtWrite(3, pose, mask, vis)])
    writer.write_targets([Target(4, 0, 3, 1)])
    ds = BopDataset(root)
    split = ds.split("test")
    frame = split.frame(4, 0)
    assert np.array_equal(frame.rgb, rgb)
    assert np.allclose(frame.depth, depth, atol=0.051)
    (gt,) = split.gt(4, 0)
    assert np.allclose(gt.pose.R, pose.R, atol=1e-8) and np.allclose(gt.pose.t, pose.t)
    assert gt.visib_fract == pytest.approx(50 / 75) and gt.bbox_visib == (5.0, 5.0, 10.0, 5.0)
    assert np.array_equal(split.mask(4, 0, 0), vis) and np.array_equal(split.mask(4, 0, 0, visible=False), mask)
    m = ds.models()[3]
    assert len(m.symmetries) == 2 and len(m.geometric_symmetries) == 72


def test_iterating_frames_is_lazy(tmp_path):
    root = tmp_path / "lazy"
    writer = BopWriter(root)
    writer.write_models({1: box_model(1).mesh})
    cam = CameraIntrinsics(500, 500, 7.5, 5.5, 16, 12)
    with writer.scene("test", 1) as scene:
        for im in range(5):
            scene.add_image(im, np.zeros((12, 16, 3), np.uint8), np.full((12, 16), 500.0), cam, 1.0, [])
    split = BopDataset(root).split("test")
    it = split.frames()
    first = next(it)
    assert first.im_id == 0 and [f.im_id for f in it] == [1, 2, 3, 4]


@pytest.mark.parametrize("count", [0, False, -2])
def test_target_with_no_instances_is_an_error_naming_the_file(tmp_path, count):
    root = handmade(tmp_path / "tiny")
    (root / "test_targets_bop19.json").write_text(json.dumps(
        [{"im_id": 7, "inst_count": count, "obj_id": 1, "scene_id": 2}]))
    with pytest.raises(DatasetError, match=r"test_targets_bop19.json: target scene 2 image 7 object 1 has inst_count"):
        BopDataset(root).split("test").targets()


def _rescale_mesh(root, factor):
    path = root / "models" / "obj_000001.ply"
    mesh = read_mesh(path)
    from dataclasses import replace

    write_ply(path, replace(mesh, vertices=np.asarray(mesh.vertices) * factor))


@pytest.mark.parametrize("factor, message", [
    (1e-3, r"measures 0\.1414\d* across.*in metres \(1000x too small\).*scale its vertices by 1000"),
    (0.1, r"in centimetres \(10x too small\).*by 10\b"),
    (3.0, r"diameter 141\.42 mm, but its mesh .*obj_000001\.ply measures 424\.26.*correct object 1's diameter"),
])
def test_a_mesh_that_disagrees_with_its_diameter_is_an_error(tmp_path, capsys, factor, message):
    """A mesh in metres gave no poses at all, silently: every threshold is a fraction of models_info's diameter."""
    from posekit.cli import main
    from posekit.synth.generator import _load_models

    root = handmade(tmp_path / "x")
    _rescale_mesh(root, factor)
    with pytest.raises(DatasetError, match=message):
        BopDataset(root).models()
    with pytest.raises(DatasetError, match=message):
        _load_models(root / "models")  # posekit synth --models
    with pytest.raises(SystemExit) as exit_:  # it found symmetries about any axis
        main(["symmetries", "--dataset", str(root), "--quiet"])
    assert exit_.value.code == 2 and "obj_000001.ply measures" in capsys.readouterr().err


def test_a_mesh_in_metres_with_its_diameter_in_metres_too_is_an_error(tmp_path):
    """The mesh and models_info.json agree, both in metres: no ground truth is needed to refuse it."""
    root = handmade(tmp_path / "x")
    _rescale_mesh(root, 1e-3)
    info_path = root / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    info["1"]["diameter"] *= 1e-3
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"obj_000001\.ply: object 1 measures 0\.1414 across \(and "
                                           r"models_info\.json says 0\.1414\): under 1 mm, so the mesh is likely in "
                                           r"metres.*by 1000"):
        BopDataset(root).models()


def test_an_inside_out_mesh_is_an_error(tmp_path):
    """Faces wound clockwise seen from outside gave AR 0.03 instead of 0.77 (three lmo-like images), silently."""
    from dataclasses import replace

    from posekit.datasets.bop import check_orientation
    from posekit.synth.generator import _load_models
    from posekit.testing import box_model

    root = handmade(tmp_path / "x")
    box = box_model(1, (100.0, 100.0, 100.0)).mesh
    path = root / "models" / "obj_000001.ply"
    write_ply(path, replace(box, faces=box.faces[:, ::-1].copy()))
    message = (r"obj_000001\.ply: object 1's mesh is inside out: its faces are wound clockwise seen from outside "
               r"\(the volume they enclose is -1e\+06 mm\^3, its convex hull's 1e\+06\).*reverse the vertex order")
    with pytest.raises(DatasetError, match=message):
        BopDataset(root).models()
    with pytest.raises(DatasetError, match=message):
        _load_models(root / "models")  # posekit synth --models
    write_ply(path, box)
    BopDataset(root).models()  # wound outwards: kept
    # Open meshes: one side missing still encloses 5/6 of the box (wound either way); a single face nothing.
    v, f = box.vertices, box.faces
    check_orientation(path, 1, v, f[:-2])
    with pytest.raises(DatasetError, match="inside out"):
        check_orientation(path, 1, v, f[:-2, ::-1])
    check_orientation(path, 1, v, f[:1, ::-1])  # no volume to tell: kept
    # a closed mesh inside out is refused however little it encloses against its hull (a thin ring)
    ring_v = np.concatenate([v * [1.0, 1.0, 0.02], v * [0.02, 1.0, 1.0]])
    ring_f = np.concatenate([f, f + 8])[:, ::-1]
    with pytest.raises(DatasetError, match="inside out"):
        check_orientation(path, 1, ring_v, ring_f)


@pytest.mark.parametrize("reversed_faces", [[0, 5], list(range(2, 12))])
def test_faces_wound_against_their_neighbours_are_reversed_with_a_warning(tmp_path, reversed_faces):
    """Two faces against the rest, or all but two: either way the reversed ones are those wound inwards."""
    from dataclasses import replace

    from posekit.render import closed_outward
    from posekit.synth.generator import _load_models
    from posekit.testing import box_model

    root = handmade(tmp_path / "x")
    box = box_model(1, (100.0, 100.0, 100.0)).mesh
    faces = box.faces.copy()
    faces[reversed_faces] = faces[reversed_faces][:, ::-1]
    path = root / "models" / "obj_000001.ply"
    write_ply(path, replace(box, faces=faces))
    message = rf"obj_000001\.ply: {len(reversed_faces)} of object 1's 12 faces were wound against their neighbours"
    with pytest.warns(RuntimeWarning, match=message):
        mesh = BopDataset(root).models()[1].mesh
    assert closed_outward(mesh.vertices, mesh.faces)
    assert np.array_equal(mesh.vertices, box.vertices) and np.array_equal(np.sort(mesh.faces, 1), np.sort(faces, 1))
    with pytest.warns(RuntimeWarning, match=message):
        _load_models(root / "models")  # posekit synth --models
    assert np.array_equal(read_mesh(path).faces, faces)  # the file is left as it is


def test_a_diameter_within_the_tolerance_of_the_mesh_is_kept(tmp_path):
    root = handmade(tmp_path / "x")
    _rescale_mesh(root, 1.4)  # 141.42 given, 198 measured: within 1.5x, the given one is used
    assert BopDataset(root).models()[1].diameter == pytest.approx(141.42)


def _tless_layout(root, folders=("models_cad", "models_reconst")):
    """A handmade dataset with its meshes in T-LESS's folders instead of models/ (models_eval/ too)."""
    import shutil

    handmade(root)
    for name in folders:
        shutil.copytree(root / "models", root / name)
    shutil.copytree(root / "models", root / "models_eval")
    shutil.rmtree(root / "models")
    return root


def test_tless_layout_reads_its_cad_models(tmp_path):
    """T-LESS ships models_cad/, models_reconst/ and models_eval/, no models/: the CAD models, as bop_toolkit."""
    ds = BopDataset(_tless_layout(tmp_path / "tless"))
    assert ds.models_folder == "models_cad"
    assert sorted(ds.models()) == [1] and ds.models()[1].diameter == pytest.approx(141.42)
    assert ds.models_eval()[1].mesh.vertices.shape == (4, 3)
    assert ds.splits == ["test"]  # no models_* folder is taken for a split
    assert ds.split("test").frame(2, 7).rgb.shape == (4, 6, 3)
    reconst = BopDataset(tmp_path / "tless", models_folder="models_reconst")
    assert reconst.models_folder == "models_reconst" and sorted(reconst.models()) == [1]
    with pytest.raises(DatasetError, match="models_fine: models folder not found"):
        BopDataset(tmp_path / "tless", models_folder="models_fine")


def test_the_only_models_folder_is_taken_and_several_are_an_error_naming_them(tmp_path):
    assert BopDataset(_tless_layout(tmp_path / "one", ("models_reconst",))).models_folder == "models_reconst"
    with pytest.raises(DatasetError, match=r"2 candidates \(models_a/, models_b/\).*ln -s models_a"):
        BopDataset(_tless_layout(tmp_path / "two", ("models_a", "models_b")))
    (tmp_path / "none" / "models_eval").mkdir(parents=True)
    with pytest.raises(DatasetError, match="not a BOP dataset"):
        BopDataset(tmp_path / "none")


def test_a_worker_reads_the_drivers_models_folder(tmp_path):
    from posekit.executors import _ShippedDataset, worker_spec
    from posekit.pipeline import Pipeline
    from posekit.registry import Combination

    ds = BopDataset(_tless_layout(tmp_path / "tless"), models_folder="models_reconst")
    spec = worker_spec(ds.split("test"), Pipeline(Combination("oracle", "ppf-masked", "none")))
    assert spec["models_folder"] == "models_reconst"
    assert _ShippedDataset(spec["root"], ds.models(), spec["models_folder"]).models_folder == "models_reconst"


def _camera_json(root, name, width, height):
    (root / name).write_text(json.dumps({"fx": 500.0, "fy": 500.0, "cx": width / 2, "cy": height / 2,
                                         "width": width, "height": height, "depth_scale": 0.1}))


def test_a_sensors_camera_file_gives_its_splits_image_size(tmp_path):
    """HB ships camera_kinect.json (1920x1080) and camera_primesense.json (640x480) beside test_primesense/:
    the split's images are the primesense's, as bop_toolkit reads them, not the first file's in name order."""
    root = handmade(tmp_path / "hb", split="test_primesense")
    _camera_json(root, "camera_kinect.json", 1920, 1080)
    _camera_json(root, "camera_primesense.json", 6, 4)
    ds = BopDataset(root)
    assert ds.camera_file("test_primesense").name == "camera_primesense.json"
    frame = ds.split("test").frame(2, 7)
    assert (frame.camera.width, frame.camera.height) == (6, 4) and frame.rgb.shape == (4, 6, 3)
    assert ds.default_camera is None  # no camera.json, two sensors: none is the dataset's


def test_two_camera_files_and_no_match_take_the_size_from_the_images(tmp_path):
    """YCB-V ships camera_uw.json and camera_cmu.json; its test/ images give their own size."""
    root = handmade(tmp_path / "ycbv")
    _camera_json(root, "camera_cmu.json", 1920, 1080)
    _camera_json(root, "camera_uw.json", 1280, 720)
    ds = BopDataset(root)
    assert ds.camera_file("test") is None
    assert ds.split("test").camera(2, 7)[0].width == 6
    _camera_json(root, "camera.json", 6, 4)  # a dataset's own camera.json holds for every split
    assert BopDataset(root).camera_file("test").name == "camera.json"


def test_a_split_of_several_sensors_is_the_test_splits_one(tmp_path):
    """HB: val_kinect/ and val_primesense/ beside test_primesense/: `val` is val_primesense, the sensor
    BOP evaluates; with no test split to say which, the name is asked for."""
    import shutil

    root = handmade(tmp_path / "hb", split="test_primesense")
    for name in ("val_primesense", "val_kinect"):
        shutil.copytree(root / "test_primesense", root / name)
    ds = BopDataset(root)
    assert ds.split("val").path.name == "val_primesense" and ds.has_split("val")
    assert ds.split("test").path.name == "test_primesense"
    shutil.rmtree(root / "test_primesense")
    with pytest.raises(DatasetError, match=r"split 'val' is one of 2 sensors' \(val_kinect, val_primesense\)"):
        BopDataset(root).split("val")


def test_float_depth_marks_missing_measurements_nan_or_inf_and_reads_them_as_none(tmp_path):
    """A 32-bit float depth (in depth_scale units) with NaN or inf where the sensor saw nothing: 0, as
    BOP's 16-bit depth has it, for every reader (the pose search, the depth check, VSD)."""
    root = handmade(tmp_path / "f")
    path = root / "test" / "000002" / "depth" / "000007.png"
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2] = np.nan, np.inf, -np.inf
    path.unlink()
    cv2.imwrite(str(path.with_suffix(".tif")), depth)
    got = BopDataset(root).split("test").frame(2, 7).depth
    assert np.isfinite(got).all() and (got[0, :3] == 0).all()
    np.testing.assert_allclose(got[1:], 500.0)  # 5000 units of 0.1 mm
