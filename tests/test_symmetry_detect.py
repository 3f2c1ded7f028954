"""Geometric symmetries found from meshes made here, and the ``posekit symmetries`` command."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from posekit.cli import cli
from posekit.datasets.ply import write_ply
from posekit.datasets.symmetry import symmetry_transforms
from posekit.symmetry_detect import find_symmetries, same_symmetries, surface_moments
from posekit.testing import box_model
from posekit.types import Mesh

from .plugins.verifiers.scenes import CAN_SPEC, cylinder


def prism(n: int, radius: float = 30.0, height: float = 50.0, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A closed regular n-gon prism about z (vertices (2n + 2, 3) mm, faces)."""
    a = np.arange(n) * 2 * np.pi / n
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    v = np.concatenate([np.column_stack([ring, np.full(n, -height / 2)]),
                        np.column_stack([ring, np.full(n, height / 2)]), [[0, 0, -height / 2], [0, 0, height / 2]]])
    b = np.arange(n)
    nb = (b + 1) % n
    f = np.concatenate([np.stack([b, nb, nb + n], 1), np.stack([b, nb + n, b + n], 1),
                        np.stack([np.full(n, 2 * n), nb, b], 1), np.stack([np.full(n, 2 * n + 1), b + n, nb + n], 1)])
    return v + np.asarray(centre), f


def _rotations(result) -> list[np.ndarray]:
    return [T[:3, :3] for T in result.discrete]


def test_cylinder_has_a_continuous_axis_and_a_flip():
    mesh = cylinder(n=48)
    res = find_symmetries(mesh.vertices, mesh.faces)
    assert len(res.continuous) == 1
    axis, offset = res.continuous[0]
    np.testing.assert_allclose(np.abs(axis), [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(offset, 0.0, atol=1e-3)
    assert len(res.discrete) == 1
    R = res.discrete[0][:3, :3]
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, -1], atol=1e-6)  # the flip turns the can upside down
    np.testing.assert_allclose(np.trace(R), -1.0, atol=1e-6)  # a 180-degree rotation
    assert same_symmetries(res.spec(), CAN_SPEC, diameter=100.0)


def test_axis_offset_is_the_axis_point_nearest_the_origin():
    v, f = prism(64, centre=(10.0, -5.0, 20.0))
    res = find_symmetries(v, f)
    axis, offset = res.continuous[0]
    np.testing.assert_allclose(np.abs(axis), [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(offset, [10.0, -5.0, 0.0], atol=1e-3)
    # the flip is about an axis through the centre: it moves the centre nowhere
    T = res.discrete[0]
    np.testing.assert_allclose(T[:3, :3] @ [10.0, -5.0, 20.0] + T[:3, 3], [10.0, -5.0, 20.0], atol=1e-3)


def test_box_has_three_two_fold_axes():
    mesh = box_model(size=(60.0, 40.0, 30.0)).mesh
    res = find_symmetries(mesh.vertices, mesh.faces)
    assert not res.continuous
    got = sorted(tuple(np.round(np.diag(R)).astype(int)) for R in _rotations(res))
    assert got == [(-1, -1, 1), (-1, 1, -1), (1, -1, -1)]
    for R in _rotations(res):
        np.testing.assert_allclose(R, np.diag(np.diag(R)), atol=1e-6)
    np.testing.assert_allclose(res.discrete[:, :3, 3], 0.0, atol=1e-3)


@pytest.mark.parametrize(("n", "count"), [(5, 9), (6, 11)])
def test_regular_prism_has_its_dihedral_group(n, count):
    # n - 1 rotations about the axis and n flips perpendicular to it
    v, f = prism(n)
    res = find_symmetries(v, f)
    assert len(res.discrete) == count
    about_axis = [R for R in _rotations(res) if R[2, 2] > 0.99]
    angles = sorted(np.round(np.degrees(np.arctan2(R[1, 0], R[0, 0])) % 360).astype(int) for R in about_axis)
    assert angles == [360 // n * k for k in range(1, n)]


def test_cube_has_the_rotation_group_of_order_24():
    mesh = box_model(size=(40.0, 40.0, 40.0)).mesh
    res = find_symmetries(mesh.vertices, mesh.faces)
    assert len(res.discrete) == 23
    # every element is a signed permutation matrix with determinant 1
    for R in _rotations(res):
        assert np.allclose(np.abs(R).sum(0), 1) and np.allclose(np.abs(R).max(0), 1)
        assert np.isclose(np.linalg.det(R), 1.0)


def _asymmetric() -> Mesh:
    mesh = box_model(size=(60.0, 40.0, 30.0)).mesh
    v = mesh.vertices.copy()
    v[np.argmax(v.sum(1))] += [15.0, 8.0, 5.0]  # one corner pulled out
    return Mesh(v, mesh.faces)


def test_asymmetric_mesh_has_none():
    mesh = _asymmetric()
    res = find_symmetries(mesh.vertices, mesh.faces)
    assert not res.is_symmetric and res.spec() == {} and res.describe() == "none"
    assert len(res.transforms(np.radians(2.5))) == 1


def test_tolerance_is_relative_to_the_diameter():
    # a box 60 x 40.6 x 30: its 2-fold axes hold to 0.3 mm; the 40.6 ~ 40 x 1.015 side does not
    # make it square, but a 4-fold test would pass with a loose enough tolerance
    mesh = box_model(size=(40.0, 40.6, 60.0)).mesh
    strict = find_symmetries(mesh.vertices, mesh.faces, tolerance=0.002)
    loose = find_symmetries(mesh.vertices, mesh.faces, tolerance=0.02)
    assert len(strict.discrete) == 3 and len(loose.discrete) == 7


def test_surface_moments_of_a_box():
    mesh = box_model(size=(60.0, 40.0, 30.0)).mesh
    centre, cov = surface_moments(mesh.vertices, mesh.faces)
    np.testing.assert_allclose(centre, 0.0, atol=1e-9)
    # E[x^2] over the surface of a box with half sides a, b, c: faces +-x (area 4bc) have x^2 = a^2,
    # the four others (areas 4ac, 4ab) average a^2 / 3
    a, b, c = 30.0, 20.0, 15.0
    areas = np.array([b * c, a * c, a * b])
    exx = (areas[0] * a**2 + (areas[1] + areas[2]) * a**2 / 3) / areas.sum()
    np.testing.assert_allclose(cov[0, 0], exx, rtol=1e-9)
    np.testing.assert_allclose(cov[0, 1], 0.0, atol=1e-9)


# --------------------------------------------------------------------------- the command
def _models_folder(tmp_path):
    root = tmp_path / "ds"
    folder = root / "models"
    folder.mkdir(parents=True)
    meshes = {1: cylinder(n=48), 2: box_model(size=(60.0, 40.0, 30.0)).mesh, 3: _asymmetric()}
    for obj_id, mesh in meshes.items():
        write_ply(folder / f"obj_{obj_id:06d}.ply", mesh)
    info = {str(k): {"diameter": 100.0} for k in meshes}
    (folder / "models_info.json").write_text(json.dumps(info))
    # declared: right for the can and the asymmetric object, wrong for the box (said to be a can)
    geo = {"1": CAN_SPEC, "2": CAN_SPEC, "3": {}}
    (folder / "models_symmetries_geometric.json").write_text(json.dumps(geo))
    return root


def test_command_prints_each_object_and_writes_json(tmp_path):
    root = _models_folder(tmp_path)
    out = tmp_path / "found.json"
    res = CliRunner().invoke(cli, ["symmetries", "--dataset", str(root), "--json", str(out), "--quiet"],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    rows = {line.split()[0]: line for line in res.output.splitlines() if line[:1].isdigit()}
    assert "continuous about [0, 0, 1] + 1 discrete" in rows["1"] and rows["1"].endswith("same")
    assert "3 discrete" in rows["2"] and rows["2"].endswith("differs")
    assert "none" in rows["3"] and rows["3"].endswith("same")
    found = json.loads(out.read_text())
    assert set(found) == {"1", "2", "3"} and found["3"] == {}
    assert len(symmetry_transforms(found["1"], np.radians(2.5))) == 144
    assert len(symmetry_transforms(found["2"])) == 4


def test_command_json_to_stdout(tmp_path):
    root = _models_folder(tmp_path)
    res = CliRunner().invoke(cli, ["symmetries", "--models", str(root / "models"), "--json", "-", "--quiet"],
                             catch_exceptions=False)
    assert res.exit_code == 0
    text = res.output[res.output.index("{"):]
    assert set(json.loads(text)) == {"1", "2", "3"}


def test_command_errors(tmp_path):
    from posekit.errors import PosekitError

    (tmp_path / "empty").mkdir()
    with pytest.raises(PosekitError, match="no obj_NNNNNN.ply"):
        CliRunner().invoke(cli, ["symmetries", "--models", str(tmp_path / "empty")], catch_exceptions=False)
    with pytest.raises(PosekitError, match="exactly one of --dataset DIR or --models DIR"):
        CliRunner().invoke(cli, ["symmetries"], catch_exceptions=False)
    with pytest.raises(PosekitError, match="--tolerance"):
        CliRunner().invoke(cli, ["symmetries", "--models", str(tmp_path / "empty"), "--tolerance", "2"],
                           catch_exceptions=False)
