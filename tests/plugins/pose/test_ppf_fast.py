"""The fast paths of PPF voting against slow, obvious references computed here.

Neighbour search (voxel hash, closest-point grid), the vote accumulator, the
batched torch ICP, clustering, detection selection, the dominant plane and the
batched renders, each on small data made by the test.
"""

import numpy as np
import pytest
import torch

from posekit.plugins.pose.ppf.clustering import _ALL_PAIRS, cluster_poses
from posekit.plugins.pose.ppf.estimator import (PPFFull, PPFMasked, label_alternatives, penalise_rivals, search_caps,
                                                select_detections)
from posekit.plugins.pose.ppf.features import alpha_bin, dense_pair_features, feature_key, pair_features, planar
from posekit.plugins.pose.ppf.geometry import align_to_x
from posekit.plugins.pose.ppf.model import PPFModel, PPFParams, voxel_downsample_index
from posekit.plugins.pose.ppf.neighbours import ClosestPointGrid, GridStack, VoxelHash
from posekit.plugins.pose.ppf.refine import _window_step, icp_batch, icp_refine, render_scores
from posekit.plugins.pose.ppf.scene import dominant_plane
from posekit.plugins.pose.ppf.voting import radius_pairs, vote_accumulator, voting_radius
from posekit.render import ModelRaycaster
from posekit.types import Detection, Frame, Pose
from tests.plugins.pose.conftest import CAM, DRILL_POSES, object_model, rot, table_scene, ycb_mesh

#: ICP runs as the compiled CPU kernel ("auto", numba) or as torch code (the CUDA path): both are tested.
KERNELS = ["auto", "torch"]


def _cloud(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, generator=g) * torch.tensor([200.0, 150.0, 80.0]) + torch.tensor([0.0, 0.0, 600.0])
    nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    return p, nrm


def test_voxel_hash_lists_exactly_the_pairs_within_the_radius():
    p, _ = _cloud(2000)
    q = p[::7] + 1.0
    grid = VoxelHash(p, 25.0)
    qi, pj = grid.pairs(q, 25.0, max_candidates=5000)  # tiny chunks: the chunking must not lose pairs
    d = ((q[:, None] - p[None]) ** 2).sum(-1)
    expected = set(map(tuple, torch.nonzero(d < 25.0**2).tolist()))
    assert set(zip(qi.tolist(), pj.tolist())) == expected
    assert len(expected) > 1000
    with pytest.raises(ValueError, match="exceeds the cell size"):
        grid.pairs(q, 30.0)


def test_radius_pairs_dense_and_hashed_agree():
    p, _ = _cloud(600)
    refs = torch.arange(0, 600, 5)
    a = radius_pairs(p, refs, 40.0)
    b = radius_pairs(p, refs, 40.0, VoxelHash(p, 40.0))
    assert sorted(zip(*(x.tolist() for x in a))) == sorted(zip(*(x.tolist() for x in b)))


def test_closest_point_grid_returns_a_near_sample_of_the_facing_side():
    # Two parallel faces 2 mm apart (a thin wall): normals +z on the top, -z on the bottom.
    g = torch.Generator().manual_seed(1)
    xy = torch.rand(3000, 2, generator=g) * 100.0
    top = torch.cat([xy[:1500], torch.full((1500, 1), 2.0)], 1)
    bottom = torch.cat([xy[1500:], torch.zeros(1500, 1)], 1)
    pts = torch.cat([top, bottom])
    nrm = torch.cat([torch.tensor([[0.0, 0, 1]]).expand(1500, 3), torch.tensor([[0.0, 0, -1]]).expand(1500, 3)])
    res = 4.0
    grid = ClosestPointGrid(pts, nrm, res, res * 1.87)
    q = torch.cat([torch.rand(300, 2, generator=g) * 80 + 10, torch.full((300, 1), 1.5)], 1)
    for facing, want_z in ((torch.tensor([0.0, 0, 1]), 2.0), (torch.tensor([0.0, 0, -1]), 0.0)):
        idx = grid.lookup(q, facing.expand(300, 3))
        assert (idx >= 0).all()
        assert torch.allclose(pts[idx, 2], torch.full((300,), want_z))  # the face the query faces
        true = torch.cdist(q, pts[pts[:, 2] == want_z]).min(1).values
        got = (q - pts[idx]).norm(dim=1)
        assert (got - true).max() <= 0.87 * res + 1e-4  # nearest up to the cell's half-diagonal
    far = torch.tensor([[50.0, 50.0, 40.0], [-500.0, 0.0, 0.0]])
    assert grid.lookup(far).tolist() == [-1, -1]


def test_grid_stack_looks_each_row_up_in_its_own_grid():
    p1, n1 = _cloud(500, seed=1)
    p2, n2 = _cloud(300, seed=2)
    g1 = ClosestPointGrid(p1, n1, 6.0, 6.0 * 1.87)
    g2 = ClosestPointGrid(p2 * 0.5, n2, 3.0, 3.0 * 1.87)
    stack = GridStack([g1, g2])
    q = torch.stack([p1[:50] + 0.5, p2[:50] * 0.5 + 0.3])  # (2, 50, 3): row 0 in grid 0, row 1 in grid 1
    f = torch.stack([n1[:50], n2[:50]])
    got = stack.lookup(q.double(), f.double(), torch.tensor([0, 1]))
    assert torch.equal(got[0], g1.lookup(q[0], f[0]))
    assert torch.equal(got[1], torch.where(g2.lookup(q[1], f[1]) >= 0, g2.lookup(q[1], f[1]) + 500, -1))
    assert torch.equal(stack.surface[got[1], :3].float(), p2[got[1] - 500] * 0.5)


def _reference_accumulator(model, points, normals, refs):
    """Votes by brute force: every pair, its key looked up in the table, entry by entry."""
    n_alpha = model.params.alpha_bins
    acc = np.zeros((len(refs), len(model.points), n_alpha), np.int64)
    radius = voting_radius(model)
    f = dense_pair_features(points[refs], normals[refs], align_to_x(normals[refs]), points, normals)
    keys = feature_key(f, model.dist_step, model.angle_step, model.n_angle)
    a_s = alpha_bin(f.theta, n_alpha)
    ok = (f.dist < radius) & (f.dist > 0) & ~planar(f, model.params.skip_planar_deg)
    offsets = model.offsets.numpy()
    code = model.entry_code.numpy().astype(np.int64)
    for r in range(len(refs)):
        seen = set()
        for j in torch.nonzero(ok[r]).squeeze(1).tolist():
            k, a = int(keys[r, j]), int(a_s[r, j])
            if k >= model.n_keys or (k, a) in seen:
                continue
            seen.add((k, a))
            for c in code[offsets[k]:offsets[k + 1]]:
                m_r, rest = divmod(int(c), 2 * n_alpha)
                a_m = n_alpha - rest
                acc[r, m_r, (a - a_m) % n_alpha] += 1
    return acc


def test_accumulator_equals_the_all_pairs_reference():
    model = object_model(1, ycb_mesh())
    ppm = PPFModel.build(model, PPFParams(skip_planar_deg=12.0), use_cache=False)
    pose = Pose(rot([1, 0.2, 0.4], 35), np.array([10.0, 0.0, 700.0]))
    g = torch.Generator().manual_seed(3)
    sub = torch.randperm(len(ppm.dense_points), generator=g)[:350]
    R = torch.tensor(pose.R, dtype=torch.float32)
    pts = ppm.dense_points[sub] @ R.T + torch.tensor(pose.t, dtype=torch.float32)
    nrm = ppm.dense_normals[sub] @ R.T
    refs = torch.arange(0, 350, 23)
    expected = _reference_accumulator(ppm, pts, nrm, refs)
    assert expected.sum() > 10_000
    dense = vote_accumulator(ppm, pts, nrm, refs)
    hashed = vote_accumulator(ppm, pts, nrm, refs, grid=VoxelHash(pts, voting_radius(ppm)))
    np.testing.assert_array_equal(dense.numpy(), expected)
    np.testing.assert_array_equal(hashed.numpy(), expected)


def test_pair_features_agree_with_the_dense_matrices():
    p, n = _cloud(60)
    R = align_to_x(n[:7])
    dense = dense_pair_features(p[:7], n[:7], R, p, n)
    r, j = torch.meshgrid(torch.arange(7), torch.arange(60), indexing="ij")
    r, j = r.reshape(-1), j.reshape(-1)
    pw = pair_features(p[r], n[r], R[r], p[j], n[j])
    for name in ("dist", "a1", "a2", "a3", "theta"):
        assert torch.allclose(getattr(pw, name), getattr(dense, name).reshape(-1), atol=2e-4), name


def _drill_surface():
    model = object_model(1, ycb_mesh())
    return model, PPFModel.build(model, PPFParams(), use_cache=False)


def _scene_of(ppm, pose, noise=0.0, seed=0):
    """The model's camera-facing dense samples at ``pose`` (camera frame), with normals."""
    R = torch.tensor(pose.R, dtype=torch.float64)
    t = torch.tensor(pose.t, dtype=torch.float64)
    p = ppm.dense_points.double() @ R.T + t
    n = ppm.dense_normals.double() @ R.T
    facing = (p * n).sum(1) < 0
    p, n = p[facing], n[facing]
    if noise:
        g = torch.Generator().manual_seed(seed)
        p = p + torch.randn(p.shape, generator=g, dtype=torch.float64) * noise
    return p.float(), n.float()


def _perturbed(pose, deg, mm, axis):
    dR = torch.from_numpy(rot(axis, deg))
    return (torch.tensor(pose.R) @ dR)[None], torch.tensor(pose.t + mm * np.asarray(axis) / np.linalg.norm(axis))[None]


@pytest.mark.parametrize("kernels", KERNELS)
def test_batched_icp_recovers_perturbed_poses_at_once(kernels):
    model, ppm = _drill_surface()
    truth = Pose(rot([0.3, 1, 0.1], 50), np.array([15.0, -10.0, 650.0]))
    q, qn = _scene_of(ppm, truth, noise=0.3)
    starts = [_perturbed(truth, 6.0, 5.0, [1, 0, 0]), _perturbed(truth, -4.0, 3.0, [0, 1, 1]),
              _perturbed(truth, 3.0, -6.0, [1, 1, 0])]
    R0 = torch.cat([s[0] for s in starts])
    t0 = torch.cat([s[1] for s in starts])
    d_coarse, d_fine = ppm.icp_distances
    R, t, _ = icp_batch(R0, t0, q, qn, None, GridStack([ppm.coarse_grid]), None, d_coarse, 30, kernels=kernels)
    R, t, frac = icp_batch(R, t, q, qn, None, GridStack([ppm.fine_grid]), None, d_fine, 30, kernels=kernels)
    for i in range(3):
        est = Pose(R[i].numpy(), t[i].numpy())
        assert est.rotation_error_deg(truth) < 0.5 and est.translation_error(truth) < 0.5
        assert np.allclose(R[i].numpy() @ R[i].numpy().T, np.eye(3), atol=1e-9)
    assert (frac > 0.8).all()


@pytest.mark.parametrize("kernels", KERNELS)
def test_batched_icp_matches_the_open3d_reference(kernels):
    model, ppm = _drill_surface()
    truth = Pose(rot([1, 0.2, 0.5], 120), np.array([-20.0, 5.0, 720.0]))
    q, qn = _scene_of(ppm, truth, noise=0.5, seed=2)
    R0, t0 = _perturbed(truth, 4.0, 4.0, [0, 1, 0.3])
    d_fine = ppm.icp_distances[1]
    R, t, _ = icp_batch(R0, t0, q, qn, None, GridStack([ppm.coarse_grid]), None, ppm.icp_distances[0], 30,
                        kernels=kernels)
    R, t, _ = icp_batch(R, t, q, qn, None, GridStack([ppm.fine_grid]), None, d_fine, 30, kernels=kernels)
    Ro, to, _ = icp_refine(R0[0].numpy(), t0[0].numpy(), ppm.points.double().numpy(), ppm.normals.double().numpy(),
                           q.double().numpy(), qn.double().numpy(), ppm.icp_distances[0], 30)
    Ro, to, _ = icp_refine(Ro, to, ppm.dense_points.double().numpy(), ppm.dense_normals.double().numpy(),
                           q.double().numpy(), qn.double().numpy(), d_fine, 30)
    ours, theirs = Pose(R[0].numpy(), t[0].numpy()), Pose(Ro, to)
    assert ours.rotation_error_deg(theirs) < 0.3 and ours.translation_error(theirs) < 0.5
    assert ours.rotation_error_deg(truth) < 0.5


@pytest.mark.parametrize("kernels", KERNELS)
def test_each_icp_pose_is_refined_as_if_alone(kernels):
    # A pose stops when its own update is below the tolerance; the others go on without it, over only
    # the columns they use. So a batch gives each pose what a batch of that pose alone gives.
    model, ppm = _drill_surface()
    truth = Pose(rot([0.3, 1, 0.1], 50), np.array([15.0, -10.0, 650.0]))
    q, qn = _scene_of(ppm, truth, noise=0.3)
    starts = [_perturbed(truth, 0.0, 0.0, [1, 0, 0]), _perturbed(truth, 8.0, 6.0, [1, 0, 0]),
              _perturbed(truth, -3.0, 2.0, [0, 1, 1])]
    R0 = torch.cat([s[0] for s in starts])
    t0 = torch.cat([s[1] for s in starts])
    # Each pose may use a prefix of its own length (as the estimator pads them): 40%, 100%, 70%.
    use = torch.zeros(3, len(q), dtype=torch.bool)
    for i, share in enumerate((0.4, 1.0, 0.7)):
        use[i, : int(share * len(q))] = True
    grids = GridStack([ppm.fine_grid])
    d = 2 * ppm.icp_distances[1]
    # A coarse tolerance, so that the poses stop at different iterations.
    R, t, frac = icp_batch(R0, t0, q, qn, use, grids, None, d, 25, tolerance=3e-3, kernels=kernels)
    for i in range(3):
        Ri, ti, fi = icp_batch(R0[i:i + 1], t0[i:i + 1], q, qn, use[i:i + 1], grids, None, d, 25, tolerance=3e-3,
                               kernels=kernels)
        np.testing.assert_allclose(R[i].numpy(), Ri[0].numpy(), atol=1e-7)  # float32 sums of other shapes
        np.testing.assert_allclose(t[i].numpy(), ti[0].numpy(), atol=1e-4)
        assert float(frac[i]) == pytest.approx(float(fi[0]))
    for i in range(3):
        assert Pose(R[i].numpy(), t[i].numpy()).rotation_error_deg(truth) < 1.0


@pytest.mark.parametrize("kernels", KERNELS)
def test_icp_uses_only_the_points_each_pose_may_use(kernels):
    model, ppm = _drill_surface()
    truth = Pose(rot([0, 1, 0], 30), np.array([0.0, 0.0, 600.0]))
    q, qn = _scene_of(ppm, truth)
    R0, t0 = _perturbed(truth, 3.0, 3.0, [1, 0, 0])
    use = torch.zeros(2, len(q), dtype=torch.bool)
    use[0] = True  # pose 0 sees every point, pose 1 none: it must not move
    R, t, frac = icp_batch(R0.repeat(2, 1, 1), t0.repeat(2, 1), q, qn, use, GridStack([ppm.fine_grid]), None,
                           3 * ppm.icp_distances[1], 20, kernels=kernels)
    assert Pose(R[0].numpy(), t[0].numpy()).rotation_error_deg(truth) < 0.5
    assert torch.allclose(R[1], R0[0], atol=1e-9) and torch.allclose(t[1], t0[0], atol=1e-9)
    assert float(frac[1]) == 0.0


@pytest.mark.parametrize("kernels", KERNELS)
def test_icp_finds_no_match_where_its_own_grid_stores_no_sample(kernels):
    # Two patches in one stack: A's around the origin (its sample 0 there), B's 100 mm away. Scene points at the
    # origin, posed as B: every one falls outside B's grid (an empty cell), so B has no correspondence at all.
    # They are within reach of A's sample 0, the stack's global sample 0: it must not stand in for "none".
    xy = torch.stack(torch.meshgrid(torch.arange(-20.0, 21.0, 2.0), torch.arange(-20.0, 21.0, 2.0), indexing="ij"), -1)
    patch = torch.cat([xy.reshape(-1, 2), torch.zeros(len(xy.reshape(-1, 2)), 1)], 1)
    patch = torch.cat([torch.zeros(1, 3), patch[(patch != 0).any(1)]])  # sample 0 at the origin
    up = torch.tensor([0.0, 0.0, 1.0]).expand_as(patch).contiguous()
    a = ClosestPointGrid(patch, up, 1.0, 3.0)
    b = ClosestPointGrid(patch + torch.tensor([120.0, 0.0, 0.0]), up, 1.0, 3.0)
    grids = GridStack([a, b])
    g = torch.Generator().manual_seed(0)
    q = (torch.rand(1, 50, 3, generator=g) - 0.5) * torch.tensor([2.0, 2.0, 0.5])
    qn = up[:50][None].clone()
    R0, t0 = torch.eye(3, dtype=torch.float64)[None], torch.tensor([[0.0, 0.0, 0.3]], dtype=torch.float64)
    R, t, frac = icp_batch(R0, t0, q, qn, None, grids, torch.tensor([1]), torch.tensor([5.0]), 10, kernels=kernels)
    assert float(frac[0]) == 0.0
    assert torch.equal(R, R0) and torch.equal(t, t0)
    # Posed as A, the same points match A's patch and pull the pose onto it (t_z 0.3 -> 0).
    R, t, frac = icp_batch(R0, t0, q, qn, None, grids, torch.tensor([0]), torch.tensor([5.0]), 10, kernels=kernels)
    assert float(frac[0]) > 0.9 and abs(float(t[0, 2])) < 0.05


def test_the_icp_kernel_reads_the_stack_as_int32_made_once():
    # The kernel's copy of a stack: the same sample numbers (-1 where a cell stores none) in half the bytes,
    # the same grid geometry, made on first use and reused by every later ICP of that stack.
    from posekit.plugins.pose.ppf.kernels import grid_arrays

    xy = torch.stack(torch.meshgrid(torch.arange(-10.0, 11.0, 2.0), torch.arange(-10.0, 11.0, 2.0), indexing="ij"), -1)
    patch = torch.cat([xy.reshape(-1, 2), torch.zeros(len(xy.reshape(-1, 2)), 1)], 1)
    up = torch.tensor([0.0, 0.0, 1.0]).expand_as(patch).contiguous()
    grids = GridStack([ClosestPointGrid(patch, up, 1.0, 3.0), ClosestPointGrid(patch + 50.0, up, 1.0, 3.0)])
    arrays = grid_arrays(grids)
    assert grid_arrays(grids) is arrays
    origin, inv_res, high, strides, cell_base, index, surface = arrays
    assert index.dtype == np.int32 and np.array_equal(index, grids.index.numpy())
    assert (index == -1).any() and index.max() == len(grids.surface) - 1
    assert np.array_equal(cell_base, grids.cell_base.numpy()) and np.array_equal(strides, grids.strides.numpy())
    assert np.allclose(origin, grids.origin.numpy()) and np.allclose(surface, grids.surface.numpy())


def test_compiled_icp_kernel_matches_the_torch_code():
    # Two objects in one batch (a stacked grid each), each pose with its own points and usable prefix: the
    # compiled kernel and the torch code do the same arithmetic (the kernel sums its 6x6 systems in float64,
    # torch in float32), so converging poses end at the same place and match the same points.
    from posekit.plugins.pose.ppf.kernels import available

    if not available():
        pytest.skip("numba does not import here")
    _, drill = _drill_surface()
    can = PPFModel.build(object_model(2, ycb_mesh("006_mustard_bottle")), PPFParams(), use_cache=False)
    truths = [Pose(rot([0.3, 1, 0.1], 50), np.array([15.0, -10.0, 650.0])),
              Pose(rot([1, 0, 0.4], 70), np.array([-40.0, 20.0, 700.0]))]
    scenes = [_scene_of(m, p, noise=0.3, seed=i) for i, (m, p) in enumerate(zip((drill, can), truths))]
    starts = [(0, 6.0, 5.0, [1, 0, 0]), (0, -4.0, 3.0, [0, 1, 1]), (1, 5.0, -4.0, [1, 1, 0]), (1, 0.0, 0.0, [0, 0, 1])]
    S = max(len(q) for q, _ in scenes)
    q = torch.zeros(len(starts), S, 3)
    qn = torch.zeros(len(starts), S, 3)
    use = torch.zeros(len(starts), S, dtype=torch.bool)
    R0, t0 = [], []
    for h, (obj, deg, mm, axis) in enumerate(starts):
        pts, nrm = scenes[obj]
        keep = int(len(pts) * (0.6 + 0.1 * h))
        q[h, :len(pts)], qn[h, :len(pts)], use[h, :keep] = pts, nrm, True
        R, t = _perturbed(truths[obj], deg, mm, axis)
        R0.append(R)
        t0.append(t)
    R0, t0 = torch.cat(R0).double(), torch.cat(t0).double()
    which = torch.tensor([0, 0, 1, 1])
    grids = GridStack([drill.fine_grid, can.fine_grid])
    dist = torch.tensor([drill.icp_distances[1], drill.icp_distances[1], can.icp_distances[1], can.icp_distances[1]])
    Rk, tk, fk = icp_batch(R0, t0, q, qn, use, grids, which, 2 * dist, 25, kernels="auto")
    Rt, tt, ft = icp_batch(R0, t0, q, qn, use, grids, which, 2 * dist, 25, kernels="torch")
    np.testing.assert_allclose(Rk.numpy(), Rt.numpy(), atol=1e-5)
    np.testing.assert_allclose(tk.numpy(), tt.numpy(), atol=1e-3)  # mm
    np.testing.assert_allclose(fk.numpy(), ft.numpy(), atol=2e-3)
    for h, (obj, *_) in enumerate(starts):
        est = Pose(Rk[h].numpy(), tk[h].numpy())
        assert est.rotation_error_deg(truths[obj]) < 1.0 and est.translation_error(truths[obj]) < 1.0
        assert np.allclose(Rk[h].numpy() @ Rk[h].numpy().T, np.eye(3), atol=1e-9)
    # Too few matches (nothing usable): the pose stays, with fraction 0, on both paths.
    none = torch.zeros_like(use)
    for kernels in KERNELS:
        R, t, f = icp_batch(R0, t0, q, qn, none, grids, which, dist, 10, kernels=kernels)
        assert torch.allclose(R, R0, atol=1e-9) and torch.allclose(t, t0, atol=1e-9) and float(f.abs().max()) == 0.0


def test_without_the_kernels_auto_runs_the_torch_code(monkeypatch):
    # Where numba cannot run (not installed, no cache folder), "auto" is the torch code, result for result.
    import posekit.plugins.pose.ppf.kernels as kernels_module

    _, ppm = _drill_surface()
    truth = Pose(rot([0.3, 1, 0.1], 50), np.array([15.0, -10.0, 650.0]))
    q, qn = _scene_of(ppm, truth, noise=0.3)
    R0, t0 = _perturbed(truth, 6.0, 5.0, [1, 0, 0])
    grids = GridStack([ppm.fine_grid])
    torch_out = icp_batch(R0, t0, q, qn, None, grids, None, ppm.icp_distances[1], 10, kernels="torch")
    monkeypatch.setattr(kernels_module, "available", lambda: False)
    auto_out = icp_batch(R0, t0, q, qn, None, grids, None, ppm.icp_distances[1], 10, kernels="auto")
    assert all(torch.equal(a, b) for a, b in zip(torch_out, auto_out))


def _random_poses(n, seed):
    g = torch.Generator().manual_seed(seed)
    base = [torch.from_numpy(rot(a, d)).float() for a, d in (([1, 0, 0], 10), ([0, 1, 0], 100), ([1, 1, 0], 200))]
    R, t = [], []
    for i in range(n):
        jitter = torch.from_numpy(rot(torch.randn(3, generator=g).tolist(), float(torch.rand(1, generator=g)) * 12))
        R.append(base[i % 3] @ jitter.float())
        t.append(torch.tensor([100.0 * (i % 3), 0.0, 600.0]) + torch.randn(3, generator=g) * 4)
    return torch.stack(R), torch.stack(t), torch.rand(n, generator=g) * 10 + 1


def test_clustering_all_pairs_and_greedy_paths_agree(monkeypatch):
    import posekit.plugins.pose.ppf.clustering as cl

    R, t, v = _random_poses(90, 5)
    syms = torch.eye(4)[None].repeat(2, 1, 1)
    syms[1, :3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))
    fast = cluster_poses(R, t, v, syms, dist_thresh=15.0, angle_thresh_deg=18.0, max_clusters=10)
    assert 90 * 90 * 2 <= _ALL_PAIRS
    monkeypatch.setattr(cl, "_ALL_PAIRS", 0)
    slow = cluster_poses(R, t, v, syms, dist_thresh=15.0, angle_thresh_deg=18.0, max_clusters=10)
    assert [c.size for c in fast] == [c.size for c in slow]
    assert 3 <= len(fast) <= 10 and sum(c.size for c in fast) <= 90
    for a, b in zip(fast, slow):
        assert a.votes == pytest.approx(b.votes)
        assert torch.allclose(a.R, b.R, atol=1e-5) and torch.allclose(a.t, b.t, atol=1e-4)
    # The compiled assignment (the CPU default) forms the same clusters, in float32 and float64.
    for dtype in (torch.float32, torch.float64):
        compiled = cluster_poses(R.to(dtype), t.to(dtype), v.to(dtype), syms.to(dtype), dist_thresh=15.0,
                                 angle_thresh_deg=18.0, max_clusters=10, kernel=True)
        assert [c.size for c in compiled] == [c.size for c in slow]
        for a, b in zip(compiled, slow):
            assert a.votes == pytest.approx(b.votes)
            assert torch.allclose(a.R.float(), b.R, atol=1e-5) and torch.allclose(a.t.float(), b.t, atol=1e-3)


def _det(obj_id, score, box):
    m = np.zeros((CAM.height, CAM.width), bool)
    x, y, w, h = box
    m[y:y + h, x:x + w] = True
    return Detection.from_mask(obj_id, score, m)


def test_select_detections_floor_and_nms_per_object():
    a = _det(1, 0.9, (100, 100, 50, 50))
    b = _det(1, 0.8, (105, 102, 50, 50))  # IoU about 0.75 with a: the same instance
    c = _det(2, 0.7, (100, 100, 50, 50))  # same pixels, another object: kept
    d = _det(1, 0.6, (300, 100, 50, 50))  # another instance of object 1
    e = _det(1, 0.04, (400, 300, 20, 20))  # below the floor
    assert select_detections([e, d, c, b, a], 0.05, 0.5) == [a, c, d]
    assert select_detections([e, d, c, b, a], 0.0, 1.0) == [a, b, c, d, e]
    assert select_detections([e, d, c, b, a], 0.05, 0.5, max_count=2) == [a, c]


def test_select_detections_keeps_the_best_n_per_capped_object_after_the_floor_and_nms():
    a, b = _det(1, 0.9, (100, 100, 50, 50)), _det(1, 0.8, (105, 102, 50, 50))  # b repeats a: NMS drops it
    c, d, e = _det(1, 0.6, (300, 100, 50, 50)), _det(1, 0.5, (400, 300, 30, 30)), _det(1, 0.04, (10, 10, 9, 9))
    f, g = _det(2, 0.7, (100, 100, 50, 50)), _det(2, 0.3, (300, 300, 40, 40))
    dets = [g, f, e, d, c, b, a]
    assert select_detections(dets, 0.05, 0.5, per_object={1: 2}) == [a, f, c, g]  # object 2: no cap
    assert select_detections(dets, 0.05, 0.5, per_object={1: 1, 2: 1}) == [a, f]
    assert select_detections(dets, 0.05, 1.0, per_object={1: 3}) == [a, b, f, c, g]  # no NMS: b takes a place
    assert select_detections(dets, 0.0, 0.5, per_object={1: 9}) == [a, f, c, d, g, e]
    assert select_detections(dets, 0.05, 0.5, max_count=2, per_object={1: 1}) == [a, f]


def test_searches_per_instance_is_declared_for_both_variants():
    from posekit.errors import PluginError
    from posekit.plugins.pose.ppf.defaults import DEFAULTS_FULL, DEFAULTS_MASKED

    assert DEFAULTS_MASKED["searches_per_instance"] == 0 and DEFAULTS_FULL["searches_per_instance"] == 0
    assert PPFMasked(searches_per_instance=3).params["searches_per_instance"] == 3
    with pytest.raises(PluginError, match="searches_per_instance"):
        PPFMasked(searches_per_instance=-1)


def test_search_caps_are_n_times_the_frames_instance_counts():
    depth = np.zeros((CAM.height, CAM.width), np.float32)
    rgb = np.zeros((CAM.height, CAM.width, 3), np.uint8)
    frame = Frame(1, 2, CAM, rgb, depth, {1: 1, 5: 3})
    assert search_caps(frame, 2) == {1: 2, 5: 6}
    assert search_caps(frame, 0) == {}  # 0: no cap
    assert search_caps(Frame(1, 2, CAM, rgb, depth), 2) == {}  # counts unknown: no cap


def _hyp(obj_id, fit, det):
    from posekit.types import PoseHypothesis

    return PoseHypothesis(obj_id, Pose(np.eye(3), np.array([0.0, 0.0, 500.0])), fit * det.score, det)


def test_penalise_rivals_lowers_the_worse_fit_of_two_objects_on_one_region():
    a = _det(1, 0.5, (100, 100, 50, 50))
    b = _det(2, 0.9, (100, 100, 50, 50))  # the same pixels, another label, a better detection score
    c = _det(3, 0.9, (100, 130, 50, 50))  # IoU 20/80 = 0.25 with a and b: another region
    d = _det(1, 0.7, (300, 100, 40, 40))  # elsewhere
    hyps = [_hyp(1, 0.8, a), _hyp(2, 0.4, b), _hyp(3, 0.9, c), _hyp(1, 0.3, d)]
    got = penalise_rivals(hyps, 0.5, 0.2)
    # by hand: b's fit 0.4 < a's 0.8 on IoU 1 -> 0.4 * 0.9 * 0.2; a is the better fit; c, d overlap no rival enough
    assert [h.score for h in got] == pytest.approx([0.4, 0.072, 0.81, 0.21])
    assert [h.obj_id for h in got] == [1, 2, 3, 1] and got[1].pose is hyps[1].pose and got[1].detection is b
    assert penalise_rivals(hyps, 0.2, 0.2)[1].score == pytest.approx(0.072)
    assert penalise_rivals(hyps, 0.2, 0.2)[0].score == pytest.approx(0.4 * 0.2)  # c (fit 0.9) now beats a, IoU 0.25
    assert [h.score for h in penalise_rivals(hyps, 0.5, 1.0)] == [h.score for h in hyps]  # 1: off


def test_penalise_rivals_leaves_one_object_and_full_scene_hypotheses_alone():
    from posekit.types import PoseHypothesis

    a, b = _det(1, 0.9, (100, 100, 50, 50)), _det(1, 0.5, (102, 100, 50, 50))  # one object twice: not rivals
    full = PoseHypothesis(2, Pose(np.eye(3), np.array([0.0, 0.0, 500.0])), 0.95, None)  # no detection
    hyps = [_hyp(1, 0.3, a), _hyp(1, 0.9, b), full]
    assert [h.score for h in penalise_rivals(hyps, 0.5, 0.2)] == [h.score for h in hyps]


def test_ppf_masked_penalises_the_label_that_fits_the_depth_worse():
    from posekit.testing import box_model

    drill = object_model(1, ycb_mesh())
    brick = object_model(2, box_model(2, (60.0, 150.0, 110.0)).mesh)  # about the drill's size, another shape
    frame, inst = table_scene(drill.mesh, DRILL_POSES[0], drill.diameter)
    mask = inst == 0
    dets = [Detection.from_mask(1, 0.5, mask), Detection.from_mask(2, 0.9, mask)]  # the brick scored higher
    models = {1: drill, 2: brick}
    plain = {h.obj_id: h for h in PPFMasked(rival_penalty=1.0).estimate(frame, dets, models)}
    got = {h.obj_id: h for h in PPFMasked().estimate(frame, dets, models)}
    fit = {o: h.score / h.detection.score for o, h in plain.items()}
    assert fit[1] > fit[2]  # the drill explains the depth better
    assert got[1].score == pytest.approx(plain[1].score)
    assert got[2].score == pytest.approx(plain[2].score * 0.2)
    assert got[1].score > got[2].score > 0  # kept, behind the drill


def test_label_alternatives_names_each_region_with_the_objects_it_lacks():
    a = _det(1, 0.8, (100, 100, 50, 50))
    b = _det(2, 0.6, (100, 100, 50, 50))  # a's region, labelled 2
    c = _det(1, 0.4, (100, 130, 50, 50))  # IoU 0.25 with a and b: a region of its own
    got = label_alternatives([a, b, c], [1, 2, 3], 0.8, 0.5)
    # a and b name 1 and 2 on their region: each gets a copy as 3; c names only 1: copies as 2 and 3
    assert [(d.obj_id, d.score) for d in got] == [(3, 0.4), (3, 0.3), (2, 0.2), (3, 0.2)]
    assert np.array_equal(got[0].mask, a.mask) and got[0].bbox_xywh == a.bbox_xywh
    assert np.array_equal(got[2].mask, c.mask)
    # at IoU 0.2 c shares a's region: it names 1 and 2 there, and the copies as 2 are not needed
    assert [(d.obj_id, d.score) for d in label_alternatives([a, b, c], [1, 2, 3], 0.2, 0.5)] == [
        (3, 0.4), (3, 0.3), (3, 0.2)]
    assert label_alternatives([a], [1], 0.8, 0.5) == []
    # with the image's instance counts: only objects named less often than they are present get copies
    counted = label_alternatives([a, b, c], [1, 2, 3], 0.8, 0.5, {1: 2, 2: 1, 3: 1})
    assert [(d.obj_id, d.score) for d in counted] == [(3, 0.4), (3, 0.3), (3, 0.2)]  # 1 twice, 2 once: enough
    counted = label_alternatives([a, b, c], [1, 2, 3], 0.8, 0.5, {1: 2, 2: 2})
    assert [(d.obj_id, d.score) for d in counted] == [(2, 0.2)]  # 2 is named once of two; 3 is not there
    assert len(label_alternatives([a, b, c], [1, 2, 3], 0.8, 0.5, {})) == 4  # counts unknown: every object


def test_ppf_masked_expand_labels_finds_the_object_no_detection_names():
    from posekit.testing import box_model

    drill = object_model(1, ycb_mesh())
    brick = object_model(2, box_model(2, (60.0, 150.0, 110.0)).mesh)
    frame, inst = table_scene(drill.mesh, DRILL_POSES[0], drill.diameter)
    dets = [Detection.from_mask(2, 0.9, inst == 0)]  # the drill's pixels, labelled brick only
    models = {1: drill, 2: brick}
    plain = PPFMasked().estimate(frame, dets, models)
    assert [h.obj_id for h in plain] == [2]
    got = {h.obj_id: h for h in PPFMasked(expand_labels=True).estimate(frame, dets, models)}
    assert set(got) == {1, 2}
    assert got[1].detection.score == pytest.approx(0.45)  # the copy: 0.5 x the detection's score
    assert np.array_equal(got[1].detection.mask, dets[0].mask)
    err = np.linalg.norm(got[1].pose.t - DRILL_POSES[0].t)
    assert err < 0.1 * drill.diameter  # the drill is found in its pixels
    assert got[1].score / 0.45 > plain[0].score / 0.9  # the drill fits the depth better than the brick ...
    assert got[2].score == pytest.approx(plain[0].score * 0.2)  # ... which the rival penalty lowers
    # the copies go through the same selection: a floor above their scores drops them
    assert [h.obj_id for h in PPFMasked(expand_labels=True, min_det_score=0.5).estimate(frame, dets, models)] == [2]
    # the image holds a drill (and a brick, named once): the copy is made; a brick only: none is
    counted = Frame(frame.scene_id, frame.im_id, frame.camera, frame.rgb, frame.depth, {1: 1, 2: 1})
    assert {h.obj_id for h in PPFMasked(expand_labels=True).estimate(counted, dets, models)} == {1, 2}
    counted = Frame(frame.scene_id, frame.im_id, frame.camera, frame.rgb, frame.depth, {2: 1})
    assert [h.obj_id for h in PPFMasked(expand_labels=True).estimate(counted, dets, models)] == [2]


def test_ppf_masked_searches_only_n_per_instance(monkeypatch):
    est = PPFMasked(searches_per_instance=1)
    seen = []
    monkeypatch.setattr(est, "_search_detection", lambda frame, depth, det, model, clock: seen.append(det))
    monkeypatch.setattr(est, "model_for", lambda model: model)
    depth = np.zeros((CAM.height, CAM.width), np.float32)
    rgb = np.zeros((CAM.height, CAM.width, 3), np.uint8)
    dets = [_det(1, 0.9, (100, 100, 50, 50)), _det(1, 0.6, (300, 100, 50, 50)), _det(1, 0.5, (400, 300, 30, 30))]
    models = {1: object()}
    assert est.estimate(Frame(1, 2, CAM, rgb, depth, {1: 2}), dets, models) == [] and seen == dets[:2]
    seen.clear()
    assert est.estimate(Frame(1, 2, CAM, rgb, depth), dets, models) == [] and seen == dets  # no counts: all


def test_dominant_plane_finds_the_table_not_the_object():
    g = torch.Generator().manual_seed(4)
    xy = torch.rand(5000, 2, generator=g) * 600 - 300
    table = torch.cat([xy, 900.0 + 0.3 * xy[:, :1] + torch.randn(5000, 1, generator=g) * 0.5], 1)
    n_t = torch.nn.functional.normalize(torch.tensor([[0.3, 0.0, -1.0]]), dim=1).expand(5000, 3)
    box = torch.rand(800, 3, generator=g) * 60 + torch.tensor([0.0, 0.0, 800.0])
    n_b = torch.nn.functional.normalize(torch.randn(800, 3, generator=g), dim=1)
    inl = dominant_plane(torch.cat([table, box]), torch.cat([n_t, n_b]), tolerance=3.0)
    assert inl is not None and inl[:5000].float().mean() > 0.99 and inl[5000:].float().mean() < 0.02
    assert dominant_plane(box, n_b, tolerance=3.0) is None  # no plane holds a fifth of the points


def test_depth_many_equals_one_render_at_a_time():
    mesh = ycb_mesh()
    rc = ModelRaycaster({1: mesh})
    poses = [Pose(rot([1, 0, 0], 20), np.array([0.0, 0.0, 600.0])), Pose(rot([0, 1, 1], 70), np.array([40.0, 10.0, 700.0]))]
    wins = [rc.window(1, p, CAM) for p in poses]
    many = rc.depth_many(1, poses, CAM, wins)
    for p, w, d in zip(poses, wins, many):
        np.testing.assert_array_equal(d, rc.depth(1, p, CAM, w))
    strided = rc.depth_many(1, poses, CAM, wins, step=2)
    for w, d, full in zip(wins, strided, many):
        np.testing.assert_array_equal(d, full[::2, ::2])
    mixed = rc.depth_many(1, poses, CAM, wins, step=[1, 3])  # a step per pose
    np.testing.assert_array_equal(mixed[0], many[0])
    np.testing.assert_array_equal(mixed[1], many[1][::3, ::3])


def test_window_step_caps_the_rays_of_big_windows_only():
    assert _window_step((0, 0, 100, 100), 1, 0) == 1  # no cap
    assert _window_step((0, 0, 100, 100), 1, 10000) == 1  # 10,000 pixels fit
    assert _window_step((0, 0, 101, 100), 1, 10000) == 2
    assert _window_step((10, 20, 310, 320), 1, 16384) == 3  # 90,000 pixels: 2 gives 22,500, 3 gives 10,000
    assert _window_step((0, 0, 50, 50), 2, 16384) == 2  # never finer than the step asked for


def test_render_scores_with_a_ray_cap_estimate_the_full_scores():
    mesh = ycb_mesh()
    model = object_model(1, mesh)
    truth = DRILL_POSES[0]
    frame, inst = table_scene(mesh, truth, model.diameter)
    rc = ModelRaycaster({1: mesh})
    mask = inst == 0
    off = Pose(truth.R, truth.t + np.array([0.04, 0.0, 0.0]) * model.diameter)
    far = Pose(truth.R, truth.t + np.array([0.3, 0.0, 0.0]) * model.diameter)
    depth = np.asarray(frame.depth)
    tol = 0.02 * model.diameter
    area = (lambda w: (w[2] - w[0]) * (w[3] - w[1]))(rc.window(1, truth, CAM))
    full = render_scores(rc, 1, [truth, off, far], depth, CAM, tol, mask)
    capped = render_scores(rc, 1, [truth, off, far], depth, CAM, tol, mask, max_rays=area // 6)  # step 3
    assert full[0] > 0.9 and full[0] > full[1] > full[2]
    np.testing.assert_allclose(capped, full, atol=0.03)
    assert capped[0] > capped[1] > capped[2]
    assert np.array_equal(render_scores(rc, 1, [truth, off], depth, CAM, tol, mask, max_rays=10 * area), full[:2])


def test_compiled_mask_scores_equal_the_numpy_scores():
    # The compiled rays and counts (one cast for every pose, windows at their own steps) score as the numpy
    # path: the truth near 1, a shifted pose lower, a far one lower still, a pose outside the image 0.
    from posekit.plugins.pose.ppf.kernels import available

    if not available():
        pytest.skip("numba does not import here")
    mesh = ycb_mesh()
    model = object_model(1, mesh)
    truth = DRILL_POSES[0]
    frame, inst = table_scene(mesh, truth, model.diameter, noise=1.0)
    rc = ModelRaycaster({1: mesh})
    mask = inst == 0
    shifts = [0.0, 0.03, 0.1, 0.3, 40.0]
    poses = [Pose(rot([0, 0, 1], 8 * i) @ truth.R, truth.t + np.array([d, 0.0, 0.0]) * model.diameter)
             for i, d in enumerate(shifts)]
    depth = np.asarray(frame.depth)
    tol = 0.02 * model.diameter
    for step, max_rays in ((1, 0), (2, 0), (1, 3000)):
        expected = render_scores(rc, 1, poses, depth, CAM, tol, mask, step=step, max_rays=max_rays)
        got = render_scores(rc, 1, poses, depth, CAM, tol, mask, step=step, max_rays=max_rays, kernels="auto")
        np.testing.assert_allclose(got, expected, atol=1e-3)
        assert expected[0] > 0.85 and expected[0] > expected[1] > expected[2] and expected[4] == 0.0


def test_voxel_downsample_keeps_the_two_faces_of_a_thin_wall():
    xy = torch.rand(4000, 2, generator=torch.Generator().manual_seed(0)) * 20
    pts = torch.cat([torch.cat([xy, torch.full((4000, 1), 0.5)], 1), torch.cat([xy, torch.full((4000, 1), 1.0)], 1)])
    nrm = torch.cat([torch.tensor([[0.0, 0, -1]]).expand(4000, 3), torch.tensor([[0.0, 0, 1]]).expand(4000, 3)])
    # A slightly curved patch (normals within 30 degrees) in the same cells is one side.
    keep = voxel_downsample_index(pts, nrm, 5.0)
    assert len(keep) == 2 * 16  # 4 x 4 cells, two faces each
    tilt = torch.nn.functional.normalize(nrm[4000:] + torch.tensor([0.5, 0.0, 0.0]), dim=1)
    assert len(voxel_downsample_index(pts[4000:], torch.cat([nrm[4000:4001], tilt[1:]]), 5.0)) == 16


@pytest.mark.parametrize("cls", [PPFMasked, PPFFull])
def test_threads_give_the_same_hypotheses(cls):
    mesh = ycb_mesh()
    models = {1: object_model(1, mesh), 2: object_model(2, mesh)}
    frame, inst = table_scene(mesh, DRILL_POSES[0], models[1].diameter)
    dets = [Detection.from_mask(1, 1.0, inst == 0), Detection.from_mask(2, 0.9, inst == 0)]
    extra = {} if cls is PPFMasked else {"ref_stride": 20}
    arg = dets if cls is PPFMasked else None
    one = cls(threads=1, **extra).estimate(frame, arg, models)
    two = cls(threads=2, **extra).estimate(frame, arg, models)
    # Same searches, same seeds: the same poses (up to the rounding of multi-threaded reductions).
    assert len(one) == len(two) > 0
    for a, b in zip(one, two):
        assert a.obj_id == b.obj_id and a.score == pytest.approx(b.score, abs=1e-6)
        np.testing.assert_allclose(a.pose.matrix, b.pose.matrix, atol=1e-4)


def test_icp_samples_the_same_points_compiled_and_in_torch():
    # Each pose's near scene points and its seeded sample of at most max_points (a stable order of uniform
    # priorities), and the fine pass's points near any pose: the compiled passes pick what the torch code does.
    from posekit.plugins.pose.ppf.estimator import PPFVoting, _Candidates
    from posekit.plugins.pose.ppf.kernels import available

    if not available():
        pytest.skip("numba does not import here")
    _, ppm = _drill_surface()
    truth = Pose(rot([0, 1, 0], 30), np.array([0.0, 0.0, 600.0]))
    q, qn = _scene_of(ppm, truth)
    q, qn = q.float(), qn.float()
    Rs = torch.from_numpy(np.stack([truth.R, rot([1, 0, 0], 20) @ truth.R, truth.R])).double()
    ts = torch.tensor([[0.0, 0.0, 600.0], [30.0, 0.0, 610.0], [900.0, 0.0, 600.0]], dtype=torch.float64)  # 3rd: none
    for max_points in (50, 100000):
        got = [PPFVoting._near_points(q, qn, Rs, ts, ppm, torch.Generator().manual_seed(4), max_points, k)
               for k in ("auto", "torch")]
        (qa, na, ua), (qt, nt, ut) = got
        assert torch.equal(ua, ut) and torch.equal(qa, qt) and torch.equal(na, nt)
        counts = ua.sum(1).tolist()
        assert counts[2] == 0 and min(counts[:2]) == min(max_points, min(counts[:2])) and max(counts) > 40
    cand = _Candidates(None, ppm, None, Rs, ts, torch.ones(3), (q, qn), (q, qn))
    fa, ft = PPFVoting._fine_points(cand, "auto"), PPFVoting._fine_points(cand, "torch")
    assert torch.equal(fa[0], ft[0]) and torch.equal(fa[1], ft[1]) and 0 < len(fa[0]) < len(q)


def _needs_kernels():
    from posekit.plugins.pose.ppf.kernels import available

    if not available():
        pytest.skip("numba does not import here")


def test_compiled_frames_and_peak_poses_equal_the_torch_values():
    # The references' frames and the peaks' poses of the CPU path: torch's float32 values, bit for bit,
    # antiparallel normals (the rotation by pi about z) and +x included.
    _needs_kernels()
    from posekit.plugins.pose.ppf.kernels import align_to_x_cpu, vote_poses_cpu
    from posekit.plugins.pose.ppf.voting import _poses

    g = torch.Generator().manual_seed(3)
    n = torch.nn.functional.normalize(torch.randn(500, 3, generator=g), dim=1)
    n[:3] = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 1e-4, 0.0]])
    n[:3] = torch.nn.functional.normalize(n[:3], dim=1)
    frames = align_to_x_cpu(n)
    assert torch.equal(frames, align_to_x(n))
    assert torch.allclose(frames[0], torch.diag(torch.tensor([-1.0, -1.0, 1.0])))
    x = torch.tensor([1.0, 0.0, 0.0])
    assert torch.allclose(frames[10:] @ n[10:, :, None], x[:, None].expand(490, 3, 1), atol=1e-3)  # n onto +x
    _, ppm = _drill_surface()
    refs = torch.arange(0, 60, 3)
    pts = torch.randn(100, 3, generator=g) * 30 + torch.tensor([0.0, 0.0, 600.0])
    nrm = n[:100]
    # pairs that vote: each reference once per its first model entries, so the peaks are known to exist
    r_local = torch.arange(len(refs)).repeat_interleave(4)
    a_s = torch.randint(0, ppm.params.alpha_bins, (len(r_local),), generator=g)
    lo = torch.randint(0, len(ppm.entry_code) - 50, (len(r_local),), generator=g)
    count = torch.randint(1, 40, (len(r_local),), generator=g)
    args = (r_local, a_s, lo, count, ppm.entry_code, len(refs), len(ppm.points), ppm.params.alpha_bins, 3)
    from posekit.plugins.pose.ppf.kernels import vote_peaks_cpu

    peaks = vote_peaks_cpu(*args)
    assert len(peaks[0]) >= len(refs)
    R, t, v = vote_poses_cpu(*args, pts[refs], align_to_x(nrm[refs]), ppm.ref_R, ppm.points)
    Rt, tt, vt = _poses(ppm, pts[refs], nrm[refs], *peaks, ref_R=align_to_x(nrm[refs]))
    assert torch.equal(R, Rt) and torch.equal(t, tt) and torch.equal(v, vt)


def test_compiled_windows_equal_projected_window():
    # Every pose's window in one pass: projected_window's, None where nothing is in front of the camera,
    # the whole image where the model reaches behind it.
    _needs_kernels()
    from posekit.plugins.pose.ppf._numba import hull_windows
    from posekit.render import hull_vertices, projected_window

    hull = hull_vertices(ycb_mesh().vertices)
    g = np.random.default_rng(0)
    poses = [Pose(rot(g.normal(size=3), g.uniform(0, 180)), np.array([g.uniform(-300, 300), g.uniform(-200, 200),
                                                                      g.uniform(300, 1500)])) for _ in range(60)]
    poses += [Pose(np.eye(3), np.array([0.0, 0.0, 20.0])), Pose(np.eye(3), np.array([0.0, 0.0, -500.0])),
              Pose(np.eye(3), np.array([5000.0, 0.0, 600.0]))]  # straddling the camera, behind it, off the image
    R, t = np.stack([p.R for p in poses]), np.stack([p.t for p in poses])
    got, ok = hull_windows(hull, R, t, CAM.fx, CAM.fy, CAM.cx, CAM.cy, CAM.width, CAM.height)
    want = [projected_window(hull, p, CAM) for p in poses]
    assert [w is not None for w in want] == ok.tolist()
    assert all(tuple(int(v) for v in got[i]) == w for i, w in enumerate(want) if w is not None)
    assert want[-3] == (0, 0, CAM.width, CAM.height) and want[-2] is None and want[-1] is None


def test_compiled_region_points_and_partner_sample_equal_the_torch_code():
    _needs_kernels()
    from posekit.plugins.pose.ppf._numba import near_pick, partner_pick, region_points
    from posekit.plugins.pose.ppf.voting import _partner_share

    g = torch.Generator().manual_seed(1)
    pts = torch.randn(30, 40, 3, generator=g)
    nrm = torch.nn.functional.normalize(torch.randn(30, 40, 3, generator=g), dim=-1)
    ok, region, core = (torch.rand(30, 40, generator=g) < f for f in (0.8, 0.6, 0.4))
    got = region_points(pts.numpy(), nrm.numpy(), ok.numpy(), region.numpy(), core.numpy())
    valid = ok & region
    assert np.array_equal(got[0], pts[valid].numpy()) and np.array_equal(got[1], nrm[valid].numpy())
    assert np.array_equal(got[2], core[valid].numpy())
    # the partner sample: torch's draws against each reference's share (torch's reciprocal-times-n rounding)
    r_local = torch.sort(torch.randint(0, 7, (3000,), generator=g)).values
    pos = torch.sort(torch.randperm(5000, generator=g)[:3000]).values
    geo = torch.randn(3000, 6, generator=g)
    u = torch.rand(5000, generator=g)
    r_np, geo_np = partner_pick(u.numpy(), pos.numpy(), r_local.numpy(), geo.numpy(), 7, 60)
    keep = torch.nonzero(u[pos] < _partner_share(r_local, 7, 60)[r_local]).squeeze(1)
    assert np.array_equal(r_np, r_local[keep].numpy()) and np.array_equal(geo_np, geo[keep].numpy())
    assert 7 * 40 < len(r_np) < 7 * 80
    # the fine ICP samples: near any centre, then thinned on the voxel grid
    p, n = pts.reshape(-1, 3) * 50, nrm.reshape(-1, 3)
    centres = p[:2].clone()
    fine = near_pick(p.numpy(), n.numpy(), centres.numpy(), np.float32(60.0**2), np.float32(10.0))
    d = p[:, None] - centres[None]
    near = ((d * d).sum(-1) < 60.0**2).any(1)
    keep = voxel_downsample_index(p[near], n[near], 10.0)
    assert np.array_equal(fine[0], p[near][keep].numpy()) and np.array_equal(fine[1], n[near][keep].numpy())
    assert 0 < len(fine[0]) < int(near.sum())


def test_cluster_arrays_are_the_clusters_of_cluster_poses():
    from posekit.plugins.pose.ppf.clustering import cluster_arrays

    R, t, v = _random_poses(90, 5)
    syms = torch.eye(4)[None]
    for kernel in (True, False):
        clusters = cluster_poses(R, t, v, syms, dist_thresh=15.0, angle_thresh_deg=18.0, max_clusters=10,
                                 kernel=kernel)
        Ra, ta, va = cluster_arrays(R, t, v, syms, dist_thresh=15.0, angle_thresh_deg=18.0, max_clusters=10,
                                    kernel=kernel)
        assert len(clusters) == len(va) >= 3
        assert torch.equal(Ra, torch.stack([c.R for c in clusters]))
        assert torch.equal(ta, torch.stack([c.t for c in clusters]))
        assert va.tolist() == [c.votes for c in clusters] and va.dtype == torch.float64
        assert va.tolist() == sorted(va.tolist(), reverse=True)
    empty = cluster_arrays(R[:0], t[:0], v[:0], syms, dist_thresh=15.0, kernel=True)
    assert [len(x) for x in empty] == [0, 0, 0]


@pytest.mark.parametrize("cls", [PPFMasked, PPFFull])
def test_compiled_and_torch_searches_give_the_same_hypotheses(cls):
    # One scene, both code paths: the compiled passes reproduce the torch code's search (float rounding aside).
    mesh = ycb_mesh()
    models = {1: object_model(1, mesh)}
    frame, inst = table_scene(mesh, DRILL_POSES[0], models[1].diameter)
    dets = [Detection.from_mask(1, 1.0, inst == 0)] if cls is PPFMasked else None
    extra = {} if cls is PPFMasked else {"ref_stride": 20}
    auto = cls(kernels="auto", **extra).estimate(frame, dets, models)
    plain = cls(kernels="torch", **extra).estimate(frame, dets, models)
    assert len(auto) == len(plain) > 0
    a, b = auto[0], plain[0]
    assert a.score == pytest.approx(b.score, abs=0.02)
    assert np.degrees(np.arccos(np.clip((np.trace(a.pose.R.T @ b.pose.R) - 1) / 2, -1, 1))) < 1.0
    assert np.linalg.norm(a.pose.t - b.pose.t) < 2.0
    truth = DRILL_POSES[0]
    assert np.linalg.norm(a.pose.t - truth.t) < 10.0
