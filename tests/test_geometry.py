"""posekit.geometry: values computed by hand."""
import numpy as np
import pytest

from posekit.geometry import closed, enclosed_volume, inconsistent_faces, mesh_diameter
from posekit.testing import box_model


def test_box_diameter_is_its_space_diagonal():
    corners = np.array([[x, y, z] for x in (0, 10) for y in (0, 20) for z in (0, 40)], float)
    inner = np.random.default_rng(0).uniform([1, 1, 1], [9, 19, 39], size=(500, 3))
    assert mesh_diameter(np.vstack([inner, corners])) == pytest.approx(np.sqrt(10**2 + 20**2 + 40**2))


def test_chunks_and_flat_sets_give_the_exact_maximum():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3))
    brute = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1).max())
    assert mesh_diameter(pts, chunk=7) == pytest.approx(brute)
    flat = np.c_[rng.uniform(size=(50, 2)), np.zeros(50)]  # no 3D hull
    assert mesh_diameter(flat) == pytest.approx(np.sqrt(((flat[:, None] - flat[None]) ** 2).sum(-1).max()))
    assert mesh_diameter(np.array([[1.0, 2.0, 3.0]])) == 0.0
    with pytest.raises(ValueError, match="no vertices"):
        mesh_diameter(np.zeros((0, 3)))


def test_enclosed_volume_of_a_box_by_hand_and_its_sign():
    mesh = box_model(1, (60.0, 40.0, 30.0)).mesh
    v, f = mesh.vertices, mesh.faces
    assert enclosed_volume(v, f) == pytest.approx(60 * 40 * 30)
    assert enclosed_volume(v, f[:, ::-1]) == pytest.approx(-60 * 40 * 30)  # inside out
    assert enclosed_volume(v + [500.0, -70.0, 20.0], f) == pytest.approx(60 * 40 * 30)  # wherever it lies
    assert closed(v, f) and closed(v, f[:, ::-1]) and not closed(v, f[:-2])


def test_inconsistent_faces_counts_the_faces_beside_a_reversed_one():
    mesh = box_model(1).mesh
    v, f = mesh.vertices, mesh.faces
    assert inconsistent_faces(v, f) == 0 and inconsistent_faces(v, f[:, ::-1]) == 0  # consistent either way
    assert inconsistent_faces(v, f[:-2]) == 0  # open, but consistent
    one = f.copy()
    one[0] = one[0][::-1]
    assert inconsistent_faces(v, one) == 4  # the reversed face and its three neighbours
    seams = v[f.reshape(-1)]  # every face with its own vertices: the edges still meet by position
    assert inconsistent_faces(seams, np.arange(len(seams)).reshape(-1, 3)[[0] + list(range(1, 12))][:, ::-1]) == 0
