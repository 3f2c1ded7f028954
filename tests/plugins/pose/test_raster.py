"""The compiled z-buffer against open3d's ray cast: the same depths at the same samples, on meshes the tests make."""

import numpy as np
import pytest

from posekit.plugins.pose.ppf.refine import render_scores
from posekit.render import ModelRaycaster, closed_outward
from posekit.types import CameraIntrinsics, Mesh, Pose
from tests.plugins.pose.conftest import CAM, DRILL_POSES, object_model, rot, table_scene, ycb_mesh


def _needs_kernels():
    from posekit.plugins.pose.ppf.kernels import available

    if not available():
        pytest.skip("numba does not import here")


def _cube(size=40.0):
    """An axis-aligned cube centred at 0, faces wound outward (12 triangles)."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64) * size / 2
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    return v, f


def test_closed_outward_tells_closed_solids_from_open_or_inverted_meshes():
    v, f = _cube()
    assert closed_outward(v, f)
    assert not closed_outward(v, f[:, ::-1])  # wound inward: negative volume
    assert not closed_outward(v, f[:-2])  # one side missing: open edges
    assert not closed_outward(v, np.concatenate([f, f[:1]]))  # a face twice
    assert not closed_outward(v, np.array([[0, 0, 1]] + f[1:].tolist()))  # degenerate
    # Two disjoint cubes, and one whose faces each have their own vertices (texture seams), are closed.
    assert closed_outward(np.concatenate([v, v + 100.0]), np.concatenate([f, f + 8]))
    seams = v[f.reshape(-1)]
    assert closed_outward(seams, np.arange(len(seams)).reshape(-1, 3))
    assert closed_outward(ycb_mesh().vertices, ycb_mesh().faces)


def _poses(n, seed, depth=(450.0, 900.0)):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        axis = rng.normal(size=3)
        t = np.array([rng.uniform(-120, 120), rng.uniform(-90, 90), rng.uniform(*depth)])
        out.append(Pose(rot(axis, rng.uniform(0, 360)), t))
    return out


def _compare(rc, poses, steps, cull):
    """The rasteriser's and the ray cast's samples of every pose's window, at its step."""
    from posekit.plugins.pose.ppf._numba import raster_windows

    wins = [rc.window(1, p, CAM) for p in poses]
    keep = [i for i, w in enumerate(wins) if w is not None]
    poses, wins, steps = [poses[i] for i in keep], [wins[i] for i in keep], [steps[i] for i in keep]
    cast = np.concatenate([d.reshape(-1) for d in rc.depth_many(1, poses, CAM, wins, steps)])
    R = np.stack([p.R for p in poses]).astype(np.float64)
    t = np.stack([p.t for p in poses]).astype(np.float64)
    z, ok = raster_windows(rc.vertices(1).astype(np.float64), rc.faces(1), cull, R, t, np.asarray(wins, np.int64),
                           np.asarray(steps, np.int64), CAM.fx, CAM.fy, CAM.cx, CAM.cy)
    assert ok.all()
    return cast, np.where(np.isfinite(z), z, 0.0)


@pytest.mark.parametrize("cull", [False, True])
def test_raster_depths_equal_the_ray_cast(cull):
    _needs_kernels()
    mesh = ycb_mesh()
    rc = ModelRaycaster({1: mesh})
    assert rc.closed(1)
    poses = _poses(24, 0)
    cast, z = _compare(rc, poses, [1 + i % 3 for i in range(len(poses))], cull)
    hit = cast > 0
    assert hit.sum() > 20000
    # The same pixels are hit but for samples on a silhouette edge, where float32 rays and the
    # float64 edge test may round to either side.
    assert ((z > 0) != hit).sum() <= 1e-3 * hit.sum()
    both = hit & (z > 0)
    np.testing.assert_allclose(z[both], cast[both], atol=0.05)


def test_raster_of_an_open_mesh_without_culling_sees_its_inside():
    # A box without its lid, looked into from above: the inner faces (wound away from the camera) are what
    # a ray cast sees through the opening. The mesh is not closed, so no culling, and the depths agree.
    _needs_kernels()
    v, f = _cube(60.0)
    open_faces = np.delete(f, [8, 9], axis=0)  # the two triangles of the side facing -z, the camera's
    rc = ModelRaycaster({1: Mesh(v, open_faces)})
    assert not rc.closed(1)
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 400.0]))
    cast, z = _compare(rc, [pose], [1], cull=False)
    hit = cast > 0
    assert hit.sum() > 500 and (cast[hit] > 400.0).any()  # the far (inner) side of the box is seen
    assert ((z > 0) != hit).sum() <= 5
    both = hit & (z > 0)
    np.testing.assert_allclose(z[both], cast[both], atol=0.05)
    _, culled = _compare(rc, [pose], [1], cull=True)  # culling would drop the inside: why it needs a closed mesh
    assert (culled > 0).sum() < 0.5 * hit.sum()


def test_rasterise_casts_rays_for_a_pose_reaching_behind_the_camera():
    _needs_kernels()
    from posekit.plugins.pose.ppf.refine import rasterise

    mesh = ycb_mesh()
    rc = ModelRaycaster({1: mesh})
    near = Pose(np.eye(3), np.array([0.0, 0.0, 10.0]))  # the drill's centre 10 mm away: part of it behind the camera
    assert (mesh.vertices[:, 2] + 10.0 <= 0).any()
    poses = [DRILL_POSES[0], near]
    wins = [rc.window(1, p, CAM) for p in poses]
    steps = [2, 4]
    z = rasterise(rc, 1, poses, np.asarray(wins, np.int64), np.asarray(steps, np.int64), CAM)
    cast = np.concatenate([d.reshape(-1) for d in rc.depth_many(1, poses, CAM, wins, steps)])
    n0 = len(rc.depth_many(1, poses[:1], CAM, wins[:1], steps[:1])[0].reshape(-1))
    np.testing.assert_array_equal(np.where(np.isfinite(z[n0:]), z[n0:], 0.0), cast[n0:])  # the cast itself
    assert (cast[n0:] > 0).sum() > 100


def test_render_scores_rank_poses_alike_by_raster_and_by_ray_cast():
    # kernels "auto" rasterises, "torch" casts rays: the same scores to within a few edge pixels, with a
    # mask and without (the full-scene surface score).
    _needs_kernels()
    mesh = ycb_mesh()
    model = object_model(1, mesh)
    truth = DRILL_POSES[0]
    frame, inst = table_scene(mesh, truth, model.diameter, noise=1.0)
    rc = ModelRaycaster({1: mesh})
    poses = [Pose(rot([0, 0, 1], 8 * i) @ truth.R, truth.t + np.array([d, 0.0, 0.0]) * model.diameter)
             for i, d in enumerate([0.0, 0.03, 0.1, 0.3])]
    depth = np.asarray(frame.depth)
    tol = 0.02 * model.diameter
    from posekit.plugins.pose.ppf.estimator import PPFFull

    m = PPFFull().model_for(model)
    surface = (m.dense_points.numpy().astype(np.float64), m.dense_normals.numpy().astype(np.float64))
    for mask in (inst == 0, None):
        cast = render_scores(rc, 1, poses, depth, CAM, tol, mask, surface, kernels="torch")
        raster = render_scores(rc, 1, poses, depth, CAM, tol, mask, surface, kernels="auto")
        np.testing.assert_allclose(raster, cast, atol=2e-3)
        assert cast[0] > 0.5 and cast[0] > cast[1] > cast[3]


def test_rasteriser_counts_its_renders():
    _needs_kernels()
    from posekit.plugins.pose.ppf.refine import rasterise

    rc = ModelRaycaster({1: Mesh(*_cube())})
    poses = _poses(3, 1)
    wins = np.asarray([rc.window(1, p, CameraIntrinsics(500, 500, 320, 240, 640, 480)) for p in poses], np.int64)
    rasterise(rc, 1, poses, wins, np.ones(3, np.int64), CameraIntrinsics(500, 500, 320, 240, 640, 480))
    assert rc.renders == 3
