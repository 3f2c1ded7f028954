"""Procedural meshes by hand-computed areas and volumes; the objects' symmetries by their surfaces."""
from __future__ import annotations

import math

import numpy as np
import pytest

from posekit._open3d import open3d
from posekit.datasets import symmetry_transforms
from posekit.render import Renderer
from posekit.synth import textures as tx
from posekit.synth.meshes import ear_clip, extrude, lathe, make_mesh, read_binary_stl, subdivide_flat, textured_box
from posekit.synth.objects import catalogue, rot4
from posekit.types import CameraIntrinsics, Pose

CAM = CameraIntrinsics(572.4, 573.6, 159.5, 119.5, 320, 240)


def signed_volume(v, f) -> float:
    v = np.asarray(v, np.float64)
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


def area(v, f) -> float:
    v = np.asarray(v, np.float64)
    return float(np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum() / 2)


L_SHAPE = np.array([[0, 0], [70, 0], [70, 20], [20, 20], [20, 70], [0, 70]], float)  # area 70*20 + 20*50


def test_ear_clip_covers_the_polygon_once():
    tris = ear_clip(L_SHAPE)
    assert len(tris) == 4
    a, b, c = (L_SHAPE[tris[:, k]] for k in range(3))
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert (cross > 0).all() and cross.sum() / 2 == pytest.approx(2400.0)


def test_extrusion_is_closed_and_outward():
    v, f = extrude(L_SHAPE, 25.0)
    assert signed_volume(v, f) == pytest.approx(2400.0 * 25.0)
    v2, f2 = subdivide_flat(v, f, 6.0)
    assert signed_volume(v2, f2) == pytest.approx(2400.0 * 25.0)
    assert area(v2, f2) == pytest.approx(area(v, f))
    edges = np.linalg.norm(v2[f2] - v2[np.roll(f2, 1, axis=1)], axis=2)
    assert edges.max() <= 6.0 + 1e-9
    mesh = make_mesh(v2, f2)
    top = mesh.vertices[:, 2] > 12.4
    assert np.allclose(mesh.vertex_normals[top & (np.abs(mesh.vertex_normals[:, 2]) > 0.5)], [0, 0, 1], atol=1e-6)


def test_lathe_cylinder_volume_and_uv():
    r, h, n = 40.0, 100.0, 48
    pieces = [np.array([[0, 0], [r, 0]]), np.array([[r, 0], [r, h]]), np.array([[r, h], [0, h]])]
    v, f, uv = lathe(pieces, n)
    polygon_area = n / 2 * r * r * math.sin(2 * math.pi / n)  # the facetted cross-section
    assert signed_volume(v, f) == pytest.approx(polygon_area * h, rel=1e-6)
    assert uv.min() >= 0.0 and uv.max() <= 1.0


def test_textured_box_is_outward_with_atlas_uvs():
    box = textured_box((60.0, 40.0, 30.0), np.zeros((2, 3, 3), np.uint8), 3)
    assert signed_volume(box.vertices, box.faces) == pytest.approx(60 * 40 * 30)
    plus_x = box.vertex_normals[:, 0] > 0.99  # the +x face's own vertices
    u = box.uv[plus_x, 0]
    assert u.min() == pytest.approx(0.0) and u.max() == pytest.approx(1 / 3)  # cell (0, 0) of the 3 x 2 atlas


def test_binary_stl_reader(tmp_path):
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[1, 0, 0], [1, 1, 0], [0, 1, 0]]], np.float32)
    rec = np.zeros(2, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]))
    rec["v"] = tri
    path = tmp_path / "quad.stl"
    path.write_bytes(b"\0" * 80 + np.uint32(2).tobytes() + rec.tobytes())
    v, f = read_binary_stl(path)
    assert len(v) == 4 and len(f) == 2  # shared corners merged
    assert area(v, f) == pytest.approx(1.0)


def distance_to_surface(mesh, points) -> np.ndarray:
    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.mark.parametrize("profile", ["tless-like", "ycbv-like", "icbin-like"])
def test_geometric_symmetries_map_the_surface_onto_itself(profile):
    for spec in catalogue(profile):
        syms = symmetry_transforms(spec.geometric, step=math.radians(30))
        assert len(syms) > 1, spec.name
        v = spec.mesh.vertices.astype(np.float64)
        for S in syms[1:]:
            moved = v @ S[:3, :3].T + S[:3, 3]
            assert distance_to_surface(spec.mesh, moved).max() < 0.6, (spec.name, S)  # facets: < 0.6 mm
        # What the evaluation uses is the texture-aware part: none, or all, of the shape's.
        assert spec.symmetries in ({}, spec.geometric), spec.name


def test_a_quarter_turn_is_no_symmetry_of_the_tless_boxes():
    box = {s.name: s for s in catalogue("tless-like")}["box_a"]
    moved = box.mesh.vertices @ rot4((0, 0, 1), 90)[:3, :3].T
    assert distance_to_surface(box.mesh, moved).max() > 10.0


def test_the_label_tells_the_pose_that_the_shape_cannot():
    can = catalogue("ycbv-like")[0].mesh
    pose = Pose(rot4((1, 0, 0), -70)[:3, :3], [0.0, 0.0, 450.0])
    turned = pose @ Pose.from_matrix(rot4((0, 0, 1), 90))  # a symmetry of the shape
    r = Renderer({1: can})
    a, b = r.render(CAM, [(1, pose)]), r.render(CAM, [(1, turned)])
    both = (a.depth > 0) & (b.depth > 0)
    assert (a.depth > 0).sum() == pytest.approx((b.depth > 0).sum(), rel=0.01)
    assert np.median(np.abs(a.depth[both] - b.depth[both])) < 0.2  # same shape, mm
    diff = np.abs(a.rgb[both].astype(int) - b.rgb[both].astype(int)).sum(1)
    assert (diff > 60).mean() > 0.2  # different picture


def test_textures_are_pure_functions_of_the_generator():
    a = tx.label((64, 128), np.random.default_rng(3))
    b = tx.label((64, 128), np.random.default_rng(3))
    assert a.shape == (64, 128, 3) and np.array_equal(a, b)
    assert not np.array_equal(a, tx.label((64, 128), np.random.default_rng(4)))
    for make in (tx.noise_texture, tx.wood, tx.tiles, tx.fabric):
        img = make((32, 48), np.random.default_rng(0))
        assert img.shape == (32, 48, 3) and img.dtype == np.uint8 and img.std() > 1.0
