"""posekit.geometry: values computed by hand."""
import numpy as np
import pytest

from posekit.geometry import mesh_diameter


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
