import math

import numpy as np
import pytest

from posekit.types import CameraIntrinsics, Detection, Frame, InstanceCounts, Mesh, ObjectModel, Pose, PoseHypothesis


def rot_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


CAM = CameraIntrinsics(500.0, 500.0, 319.5, 239.5, 640, 480)


def test_camera_K_and_from_K_roundtrip():
    K = CAM.K
    assert K.tolist() == [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]]
    assert CameraIntrinsics.from_K(K.ravel(), 640, 480) == CAM


@pytest.mark.parametrize("K, message", [
    (CAM.K.T, r"row by row, got \[500, 0, 0, 0, 500, 0, 319.5, 239.5, 1\] \(it looks transposed"),
    (CAM.K * 2, r"row by row, got \[1000, 0, 639, 0, 1000, 479, 0, 0, 2\]$"),
    (np.array([[500, 0, 319.5], [3, 500, 239.5], [0, 0, 1]]), "row by row"),
    (np.array([[500, 2, 319.5], [0, 500, 239.5], [0, 0, 1]]), "cam_K has a skew of 2 .*model has none"),
])
def test_from_K_refuses_a_matrix_of_another_layout(K, message):
    with pytest.raises(ValueError, match=message):
        CameraIntrinsics.from_K(K, 640, 480)
    # a skew below a thousandth of fx is read as none
    assert CameraIntrinsics.from_K([500, 0.4, 319.5, 0, 500, 239.5, 0, 0, 1], 640, 480) == CAM


def test_project_by_hand():
    # x = 100 mm right at z = 1000 mm -> u = 500 * 0.1 + 319.5 = 369.5
    uv = CAM.project(np.array([[100.0, -50.0, 1000.0]]))
    assert uv[0].tolist() == pytest.approx([369.5, 214.5])


def test_backproject_inverts_project():
    depth = np.full((480, 640), 800.0, np.float32)
    pts = CAM.backproject(depth)
    uv = CAM.project(pts.reshape(-1, 3))
    v, u = np.mgrid[0:480, 0:640]
    assert np.abs(uv[:, 0] - u.ravel()).max() < 1e-3
    assert np.abs(uv[:, 1] - v.ravel()).max() < 1e-3


def test_camera_rejects_bad_values():
    with pytest.raises(ValueError, match="focal"):
        CameraIntrinsics(0, 1, 0, 0, 10, 10)
    with pytest.raises(ValueError, match="width"):
        CameraIntrinsics(1, 1, 0, 0, 10.5, 10)


def test_scaled_camera_keeps_pixel_centres():
    half = CAM.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    assert half.cx == pytest.approx(159.5)


def test_pose_compose_inverse_apply():
    a = Pose(rot_z(90), np.array([10.0, 0, 0]))
    p = np.array([[1.0, 0, 0]])
    assert a.apply(p)[0] == pytest.approx([10.0, 1.0, 0.0])
    ident = a @ a.inverse()
    assert np.allclose(ident.matrix, np.eye(4))
    assert a.rotation_error_deg(Pose.identity()) == pytest.approx(90.0)
    assert Pose.from_matrix(a.matrix).translation_error(a) == 0.0


def test_pose_is_frozen_and_readonly():
    pose = Pose(np.eye(3), np.zeros(3))
    with pytest.raises(ValueError):
        pose.R[0, 0] = 2.0
    with pytest.raises(AttributeError):
        pose.t = np.ones(3)


def test_pose_accepts_bop_precision_rejects_non_rotation():
    noisy = rot_z(30) + 1e-3
    Pose(noisy, np.zeros(3))  # real GT is orthonormal only to ~1e-3
    with pytest.raises(ValueError, match="not a rotation"):
        Pose(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="shape 3x3"):
        Pose(np.eye(4), np.zeros(3))


def test_frame_validates_and_copies():
    rgb = np.zeros((480, 640, 3), np.uint8)
    depth = np.ones((480, 640), np.float32)
    f = Frame(1, 2, CAM, rgb, depth)
    rgb[0, 0] = 255
    assert f.rgb[0, 0, 0] == 0 and not f.rgb.flags.writeable
    with pytest.raises(ValueError, match="shape 480x640x3"):
        Frame(1, 2, CAM, np.zeros((10, 10, 3), np.uint8), depth)
    with pytest.raises(ValueError, match="uint8"):
        Frame(1, 2, CAM, rgb.astype(np.float32), depth)


def test_frame_instances_are_a_read_only_picklable_mapping():
    import pickle

    rgb, depth = np.zeros((480, 640, 3), np.uint8), np.ones((480, 640), np.float32)
    counts = {3: 2, 1: 1}
    f = Frame(1, 2, CAM, rgb, depth, counts)
    counts[3] = 9
    assert dict(f.instances) == {3: 2, 1: 1} and f.instances[3] == 2 and len(f.instances) == 2
    with pytest.raises(TypeError):
        f.instances[3] = 5  # type: ignore[index]
    with pytest.raises(AttributeError, match="read-only"):
        f.instances._counts = {}  # type: ignore[attr-defined]
    again = pickle.loads(pickle.dumps(f))
    assert dict(again.instances) == {3: 2, 1: 1} and isinstance(again.instances, InstanceCounts)
    assert dict(Frame(1, 2, CAM, rgb, depth).instances) == {}  # unknown: empty
    with pytest.raises(ValueError, match="obj_id 3: give an integer count >= 1, got 0"):
        Frame(1, 2, CAM, rgb, depth, {3: 0})
    with pytest.raises(ValueError, match="obj_id 3"):
        Frame(1, 2, CAM, rgb, depth, {3: 1.5})


def test_frame_nan_depth_becomes_missing():
    depth = np.full((480, 640), np.nan, np.float32)
    f = Frame(1, 2, CAM, np.zeros((480, 640, 3), np.uint8), depth)
    assert (f.depth == 0).all()


def test_detection_from_mask_box():
    mask = np.zeros((10, 20), bool)
    mask[2:5, 3:9] = True
    det = Detection.from_mask(3, 0.5, mask)
    assert det.bbox_xywh == (3.0, 2.0, 6.0, 3.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        Detection.from_mask(3, 1.5, mask)


def test_hypothesis_score_range():
    with pytest.raises(ValueError):
        PoseHypothesis(1, Pose.identity(), -0.1)
    assert PoseHypothesis(1, Pose.identity(), 1.0).detection is None


def test_mesh_and_model_validation():
    v = np.zeros((3, 3))
    f = np.array([[0, 1, 2]])
    mesh = Mesh(v, f)
    with pytest.raises(ValueError, match="index"):
        Mesh(v, np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="together"):
        Mesh(v, f, uv=np.zeros((3, 2)))
    sym = np.stack([np.diag([-1.0, -1, 1, 1]), np.eye(4)])
    model = ObjectModel(1, mesh, 10.0, sym)
    assert np.allclose(model.symmetries[0], np.eye(4)) and len(model.symmetries) == 2
    model = ObjectModel(1, mesh, 10.0, np.diag([-1.0, -1, 1, 1]))
    assert len(model.symmetries) == 2  # identity added
    with pytest.raises(ValueError, match="diameter"):
        ObjectModel(1, mesh, 0.0)
