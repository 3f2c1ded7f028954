"""Unit tests of the PPF building blocks, values worked out by hand."""
import math

import numpy as np
import pytest
import torch

from posekit.plugins.pose.ppf.clustering import cluster_poses, symmetric_distance
from posekit.plugins.pose.ppf.geometry import (align_to_x, angle_between, matrix_to_quaternion,
                                               quaternion_to_matrix, rot_x)
from posekit.plugins.pose.ppf.features import dense_pair_features, feature_key, planar
from posekit.plugins.pose.ppf.model import PPFModel, PPFParams, voxel_downsample
from posekit.plugins.pose.ppf.scene import organised_cloud
from posekit.plugins.pose.ppf.neighbours import expand_ranges
from posekit.plugins.pose.ppf.voting import vote
from tests.plugins.pose.conftest import CAM, object_model, rot, ycb_mesh


def test_angle_between_is_robust_at_0_and_pi():
    a = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    b = torch.tensor([[1.0, 1e-8, 0], [-1.0, 1e-8, 0], [0.0, 2.0, 0]])
    got = angle_between(a, b)
    assert got.tolist() == pytest.approx([0.0, math.pi, math.pi / 2], abs=1e-6)


def test_align_to_x_maps_normals_to_x():
    n = torch.nn.functional.normalize(torch.randn(200, 3, dtype=torch.float64), dim=1)
    n[0] = torch.tensor([-1.0, 0, 0], dtype=torch.float64)  # antiparallel special case
    n[1] = torch.tensor([1.0, 0, 0], dtype=torch.float64)
    R = align_to_x(n)
    assert torch.allclose((R @ n[..., None])[..., 0], torch.tensor([1.0, 0, 0], dtype=torch.float64).expand(200, 3), atol=1e-9)
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(200, 3, 3), atol=1e-9)
    assert torch.allclose(torch.linalg.det(R), torch.ones(200, dtype=torch.float64))


def test_quaternion_roundtrip_and_rot_x():
    R = torch.from_numpy(np.stack([rot([1, 2, 3], d) for d in (0, 10, 90, 179, 180)]))
    assert torch.allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-9)
    assert torch.allclose(rot_x(torch.tensor(math.pi / 2)), torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), atol=1e-7)


def test_feature_of_a_hand_made_pair():
    # p1 at origin with normal +z, p2 one unit along x with normal +x:
    # |d| = 1, angle(n1, d) = 90, angle(n2, d) = 0, angle(n1, n2) = 90 degrees.
    p1, n1 = torch.tensor([[0.0, 0, 0]]), torch.tensor([[0.0, 0, 1]])
    p2, n2 = torch.tensor([[1.0, 0, 0]]), torch.tensor([[1.0, 0, 0]])
    f = dense_pair_features(p1, n1, align_to_x(n1), p2, n2)
    deg = [math.degrees(float(a)) for a in (f.a1[0, 0], f.a2[0, 0], f.a3[0, 0])]
    assert float(f.dist[0, 0]) == pytest.approx(1.0) and deg == pytest.approx([90.0, 0.0, 90.0], abs=1e-4)
    key = feature_key(f, dist_step=0.3, angle_step=math.radians(30), n_angle=6)
    assert int(key[0, 0]) == ((3 * 6 + 3) * 6 + 0) * 6 + 3


def test_features_match_a_direct_computation():
    g = torch.Generator().manual_seed(0)
    P = torch.randn(40, 3, generator=g) * 50 + torch.tensor([0.0, 0.0, 900.0])
    N = torch.nn.functional.normalize(torch.randn(40, 3, generator=g), dim=1)
    f = dense_pair_features(P[:5], N[:5], align_to_x(N[:5]), P, N)
    for r in range(5):
        for j in range(40):
            if r == j:
                continue
            d = P[j] - P[r]
            assert float(f.dist[r, j]) == pytest.approx(float(d.norm()), rel=1e-4)
            assert float(f.a1[r, j]) == pytest.approx(float(angle_between(N[r], d)), abs=2e-3)
            assert float(f.a2[r, j]) == pytest.approx(float(angle_between(N[j], d)), abs=2e-3)
            assert float(f.a3[r, j]) == pytest.approx(float(angle_between(N[r], N[j])), abs=2e-3)
            local = align_to_x(N[r:r + 1])[0] @ d
            assert float(f.theta[r, j]) == pytest.approx(math.atan2(float(local[2]), float(local[1])), abs=2e-3)


def test_planar_pairs():
    n = torch.tensor([[0.0, 0, 1], [0.0, 0, 1], [0.0, 1, 0]])
    p = torch.tensor([[0.0, 0, 0], [10.0, 0, 0], [0.0, 10, 0]])
    f = dense_pair_features(p[:1], n[:1], align_to_x(n[:1]), p, n)
    assert planar(f, 12.0)[0, 1:].tolist() == [True, False]  # same plane; perpendicular planes


def test_alpha_angle_in_the_normal_frame():
    # Reference normal +z is rotated onto +x; partners at +y and -y are pi apart about x.
    n = torch.tensor([[0.0, 0, 1]])
    f = dense_pair_features(torch.zeros(1, 3), n, align_to_x(n), torch.tensor([[0.0, 1, 0], [0.0, -1, 0]]),
                            torch.tensor([[0.0, 0, 1], [0.0, 0, 1]]))
    assert abs(abs(float(f.theta[0, 0] - f.theta[0, 1])) - math.pi) < 1e-6


def test_voxel_downsample_one_point_per_cell_and_side():
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [1.5, 0.1, 0.1], [0.15, 0.15, 0.15]])
    nrm = torch.tensor([[0.0, 0, 1], [0.0, 0, 1], [0.0, 0, 1], [0.0, 0, -1]])
    p, n = voxel_downsample(pts, nrm, 1.0)
    assert len(p) == 3  # two cells, and the opposite-facing point in the first cell kept apart
    assert sorted(n[:, 2].tolist()) == [-1.0, 1.0, 1.0]


def test_expand_ranges():
    out, owner = expand_ranges(torch.tensor([5, 0, 10, 3]), torch.tensor([2, 1, 3, 0]))
    assert out.tolist() == [5, 6, 0, 10, 11, 12]
    assert owner.tolist() == [0, 0, 1, 2, 2, 2]  # the empty range 3 contributes nothing


def test_table_lists_every_model_pair_under_its_key():
    model = object_model(1, ycb_mesh())
    ppm = PPFModel.build(model, PPFParams(), use_cache=False)
    n = len(ppm.points)
    assert int(ppm.offsets[-1]) == len(ppm.entry_code) == n * (n - 1)  # all ordered pairs
    rng = np.random.default_rng(0)
    for i, j in rng.integers(0, n, size=(20, 2)):
        if i == j:
            continue
        f = dense_pair_features(ppm.points[i:i + 1], ppm.normals[i:i + 1], ppm.ref_R[i:i + 1],
                                ppm.points[j:j + 1], ppm.normals[j:j + 1])
        key = feature_key(f, ppm.dist_step, ppm.angle_step, ppm.n_angle)[0, 0]
        bucket = ppm.entry_code[ppm.offsets[key]:ppm.offsets[key + 1]] // (2 * ppm.params.alpha_bins)
        assert i in bucket.tolist()


def test_coplanar_pairs_left_out_of_the_table():
    from posekit.testing import box_model

    model = box_model(1, (80.0, 60.0, 40.0))
    full = PPFModel.build(model, PPFParams(), use_cache=False)
    skip = PPFModel.build(model, PPFParams(skip_planar_deg=12.0), use_cache=False)
    n = len(full.points)
    assert len(full.entry_code) == n * (n - 1)
    # Pairs on one face: sum over faces of (face area / total area)^2 = 18% for this box.
    areas = np.array([80 * 60, 80 * 40, 60 * 40] * 2, dtype=float)
    coplanar = ((areas / areas.sum()) ** 2).sum()
    assert len(skip.entry_code) / len(full.entry_code) == pytest.approx(1 - coplanar, abs=0.03)


def test_model_cache_roundtrip(tmp_path, monkeypatch):
    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path))
    model = object_model(1, ycb_mesh())
    a = PPFModel.build(model, PPFParams())
    files = list((tmp_path / "ppf").iterdir())
    assert len(files) == 1
    b = PPFModel.build(model, PPFParams())
    assert torch.equal(a.entry_code, b.entry_code) and torch.equal(a.offsets, b.offsets)
    PPFModel.build(model, PPFParams(angle_step_deg=15.0))
    assert len(list((tmp_path / "ppf").iterdir())) == 2  # keyed by parameters


def test_voting_on_the_model_itself_peaks_at_identity():
    model = object_model(1, ycb_mesh())
    ppm = PPFModel.build(model, PPFParams(), use_cache=False)
    refs = torch.arange(0, len(ppm.points), 25)
    R, t, votes = vote(ppm, ppm.points, ppm.normals, refs, peaks_per_ref=1)
    best = torch.argsort(votes, descending=True)[:10]
    ang, dist, _ = symmetric_distance(torch.eye(3), torch.zeros(3), R[best], t[best], torch.eye(4)[None])
    assert (torch.rad2deg(ang) < 12.0).all() and (dist < 0.05 * model.diameter).all()


@pytest.mark.parametrize("kernel", [False, True], ids=["torch", "compiled"])
def test_clustering_merges_symmetric_equivalents(kernel):
    # Two poses that differ by the object's 180-degree symmetry about z are one cluster.
    S = torch.eye(4).repeat(2, 1, 1)
    S[1, :3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))
    R0 = torch.from_numpy(rot([0, 1, 1], 30)).float()
    R = torch.stack([R0, R0 @ S[1, :3, :3], torch.from_numpy(rot([1, 0, 0], 90)).float() @ R0])
    t = torch.tensor([[0.0, 0, 500], [1.0, 0, 500], [0.0, 0, 500]])
    clusters = cluster_poses(R, t, torch.tensor([5.0, 4.0, 3.0]), S, dist_thresh=10.0, angle_thresh_deg=15.0,
                             kernel=kernel)
    assert [c.size for c in clusters] == [2, 1]
    assert clusters[0].votes == 9.0 and torch.allclose(clusters[0].R, R0, atol=1e-5)
    # The member is aligned through the symmetry: t of the mean is the vote-weighted mean, (4 * 1 + 5 * 0) / 9.
    assert torch.allclose(clusters[0].t, torch.tensor([4.0 / 9.0, 0.0, 500.0]), atol=1e-4)
    assert clusters[1].votes == 3.0 and torch.allclose(clusters[1].t, t[2])


@pytest.mark.parametrize("kernel", [False, True], ids=["torch", "compiled"])
def test_clustering_seeds_by_votes_and_stops_at_max_clusters(kernel):
    # Poses 0 and 2 are 8 mm apart (within 10), pose 1 is 30 mm away; pose 3 is 12 degrees from pose 0 but
    # 30 mm from it: four poses, two clusters at most.
    R0 = torch.eye(3)
    R = torch.stack([R0, R0, R0, torch.from_numpy(rot([0, 0, 1], 12)).float()])
    t = torch.tensor([[0.0, 0, 500], [30.0, 0, 500], [8.0, 0, 500], [0.0, 30, 500]])
    v = torch.tensor([4.0, 3.0, 2.0, 1.0])
    got = cluster_poses(R, t, v, torch.eye(4)[None], dist_thresh=10.0, angle_thresh_deg=15.0, max_clusters=2,
                        kernel=kernel)
    assert [(c.size, c.votes) for c in got] == [(2, 6.0), (1, 3.0)]
    assert torch.allclose(got[0].t, torch.tensor([(4 * 0.0 + 2 * 8.0) / 6.0, 0.0, 500.0]), atol=1e-4)


def test_organised_normals_of_a_tilted_plane():
    # Plane z = 600 + 0.5 x in front of the camera: normal (0.5, 0, -1)/|.| towards the camera.
    v, u = np.mgrid[0:CAM.height, 0:CAM.width].astype(np.float64)
    xr = (u - CAM.cx) / CAM.fx
    depth = 600.0 / (1.0 - 0.5 * xr)
    cloud = organised_cloud(torch.from_numpy(depth).float(), CAM)
    n = cloud.normals[cloud.valid]
    expected = torch.tensor([0.5, 0.0, -1.0]) / math.sqrt(1.25)
    assert cloud.valid.float().mean() > 0.95
    assert torch.allclose(n.mean(0), expected, atol=1e-3)


def test_partners_at_the_edge_of_the_distance_range_do_not_break_voting():
    # Partners at the voting radius, which can be the table's distance range
    # (n_dist * dist_step), must not index past the CSR offsets: that happened on a
    # ycbv-like scene (an IndexError; the dataset-level check is in the closing note
    # of that fix). Here a table cut to 10 distance bins puts the radius there.
    import dataclasses

    model = object_model(1, ycb_mesh())
    full = PPFModel.build(model, PPFParams(), use_cache=False)
    n_dist = 10
    n_keys = n_dist * full.n_angle**3
    ppm = dataclasses.replace(full, n_dist=n_dist, offsets=full.offsets[: n_keys + 1].clone())
    edge = torch.tensor(n_dist * ppm.dist_step, dtype=torch.float32)
    d = [0.5 * edge]
    for _ in range(8):  # the float32 distances just below the edge: floor(d / step) may round up
        d.append(torch.nextafter(d[-1] if len(d) > 1 else edge, torch.tensor(0.0)))
    d = torch.stack(d)
    pts = torch.cat([torch.zeros(1, 3), torch.stack([d, torch.zeros(len(d)), torch.zeros(len(d))], 1)])
    nrm = torch.tensor([[0.0, 0.0, 1.0]]).repeat(len(pts), 1)
    nrm[1:, 0] = 0.6  # not coplanar with the reference
    nrm = nrm / nrm.norm(dim=1, keepdim=True)
    R, t, votes = vote(ppm, pts, nrm, torch.tensor([0]), peaks_per_ref=1)
    assert torch.isfinite(votes).all() and len(votes) <= 1


def _needs_numba():
    from posekit.plugins.pose.ppf.kernels import available

    if not available():
        pytest.skip("numba does not import here")


def test_compiled_voting_kernel_adds_votes_and_reads_peaks_as_worked_out_by_hand():
    # Two model points, 4 alpha bins: entry code m * 8 + (4 - alpha_m). Pairs of reference 0 vote
    # 3x (m0, bin 0), 1x (m0, bin 1), 2x (m1, bin 2); reference 1 has none; reference 2 votes once
    # (m1, bin 3). Folded counts of reference 0: m0 [3, 1, 0, 0], m1 [0, 0, 2, 0]; the 3-bin circular
    # sums: m0 [4, 4, 1, 3], m1 [0, 2, 2, 2]. Its best cells are (m0, 0) and (m0, 1), both 4 and
    # both local maxima (a plateau); reference 2's sums are 1 at m1 bins 2, 3, 0, the lowest cell first.
    _needs_numba()
    from posekit.plugins.pose.ppf.kernels import vote_peaks_cpu

    entry_code = torch.tensor([0 * 8 + 4, 1 * 8 + 4], dtype=torch.int32)  # (m0, alpha_m 0), (m1, alpha_m 0)
    pairs = [(0, 0, 0)] * 3 + [(0, 1, 0)] + [(0, 2, 1)] * 2 + [(2, 3, 1)]  # (reference, alpha_s, entry)
    r_local = torch.tensor([p[0] for p in pairs])
    a_s = torch.tensor([p[1] for p in pairs])
    lo = torch.tensor([p[2] for p in pairs])
    count = torch.ones(len(pairs), dtype=torch.int64)
    r, m, a, v = vote_peaks_cpu(r_local, a_s, lo, count, entry_code, 3, 2, 4, 2)
    assert list(zip(r.tolist(), m.tolist(), a.tolist(), v.tolist())) == [(0, 0, 0, 4.0), (0, 0, 1, 4.0),
                                                                        (2, 1, 0, 1.0), (2, 1, 2, 1.0)]
    r, m, a, v = vote_peaks_cpu(r_local, a_s, lo, count, entry_code, 3, 2, 4, 1)
    assert list(zip(r.tolist(), m.tolist(), a.tolist(), v.tolist())) == [(0, 0, 0, 4.0), (2, 1, 0, 1.0)]
    # One pair naming a bucket of both entries (alpha_s 1) votes (m0, bin 1) and (m1, bin 1): sums of 1 at
    # bins 0, 1, 2 of each, every one a local maximum.
    r, m, a, v = vote_peaks_cpu(torch.tensor([0]), torch.tensor([1]), torch.tensor([0]), torch.tensor([2]),
                                entry_code, 1, 2, 4, 8)
    assert list(zip(m.tolist(), a.tolist(), v.tolist())) == [(0, 0, 1.0), (0, 1, 1.0), (0, 2, 1.0),
                                                             (1, 0, 1.0), (1, 1, 1.0), (1, 2, 1.0)]


@pytest.mark.parametrize("max_partners", [0, 40])
def test_compiled_voting_gives_the_torch_votes(max_partners):
    # The same pairs vote (found by the same torch code, the same seeded partner sample); the kernel
    # gives every reference the same peak counts, and where a count is not tied the same pose.
    _needs_numba()
    model = object_model(1, ycb_mesh())
    ppm = PPFModel.build(model, PPFParams(), use_cache=False)
    truth = rot([0.3, 1, 0.1], 50)
    pts = ppm.points.double() @ torch.from_numpy(truth).T + torch.tensor([15.0, -10.0, 650.0], dtype=torch.float64)
    nrm = ppm.normals.double() @ torch.from_numpy(truth).T
    pts, nrm = pts.float(), nrm.float()
    refs = torch.arange(0, len(pts), 7)
    got = {k: vote(ppm, pts, nrm, refs, peaks_per_ref=3, max_partners=max_partners, seed=3, kernels=k)
           for k in ("auto", "torch")}
    (Ra, _, va), (Rt, _, vt) = got["auto"], got["torch"]
    assert len(va) == len(vt) > 0
    assert torch.equal(torch.sort(va.float()).values, torch.sort(vt.float()).values)
    # And the best peaks are near the truth.
    for R, v in ((Ra, va), (Rt, vt)):
        best = R[torch.argmax(v)].double()
        cos = ((torch.from_numpy(truth).T @ best).trace() - 1) / 2
        assert math.degrees(math.acos(float(cos.clamp(-1, 1)))) < 12.0
    if max_partners:
        return
    # The kernel's peaks, cell by cell, against the peak rule applied here to the torch accumulator
    # (folded counts, 3-bin circular sums, best 4 x 3 cells with the lower cell first among equal
    # counts, the first 3 local maxima along alpha).
    from posekit.plugins.pose.ppf.kernels import vote_peaks_cpu
    from posekit.plugins.pose.ppf.voting import _chunk_pairs, vote_accumulator, voting_radius

    acc = vote_accumulator(ppm, pts, nrm, refs).numpy().astype(np.int64)
    smooth = acc + np.roll(acc, 1, axis=2) + np.roll(acc, -1, axis=2)
    n_alpha = ppm.params.alpha_bins
    expected = []
    for r in range(len(refs)):
        flat = smooth[r].reshape(-1)
        order = np.lexsort((np.arange(len(flat)), -flat))[:12]
        kept = 0
        for c in order:
            m, b = divmod(int(c), n_alpha)
            v = flat[c]
            if v > 0 and v >= smooth[r, m, (b - 1) % n_alpha] and v >= smooth[r, m, (b + 1) % n_alpha]:
                expected.append((r, m, b, float(v)))
                kept += 1
                if kept == 3:
                    break
    pairs = _chunk_pairs(ppm, pts, nrm, refs, None, voting_radius(ppm), True, 0, 0, torch.Generator())
    got = vote_peaks_cpu(*pairs, ppm.entry_code, len(refs), len(ppm.points), n_alpha, 3)
    assert list(zip(*(x.tolist() for x in got))) == expected


def test_compiled_voxel_sampling_keeps_the_torch_points():
    # Random clouds, some with duplicated points (a 2-point side's points are equally far from its mean:
    # only rounding picks one, so both paths must round alike), every cell size: the same indices, in order.
    _needs_numba()
    from posekit.plugins.pose.ppf.model import voxel_downsample_index

    g = torch.Generator().manual_seed(0)
    for trial in range(60):
        n = int(torch.randint(1, 2000, (1,), generator=g))
        pts = torch.rand(n, 3, generator=g) * 100 - 30
        if trial % 3 == 0:
            pts = torch.round(pts / 2) * 2
        nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
        step = float(torch.rand(1, generator=g) * 10 + 0.5)
        expected = voxel_downsample_index(pts, nrm, step)
        assert torch.equal(voxel_downsample_index(pts, nrm, step, "auto"), expected)
    # Worked by hand: one cell (step 10) holding a point, a second on the same side and a third on the
    # other (normal flipped). The first side's mean is (1.5, 0, 0): its points tie, the lower index stays.
    pts = torch.tensor([[1.0, 0, 0], [2.0, 0, 0], [5.0, 5, 5], [15.0, 0, 0]])
    nrm = torch.tensor([[0.0, 0, 1], [0.0, 0, 1], [0.0, 0, -1], [0.0, 0, 1]])
    for kernels in ("auto", "torch"):
        assert voxel_downsample_index(pts, nrm, 10.0, kernels).tolist() == [0, 2, 3]


def test_compiled_consistency_scores_equal_the_torch_scores():
    # A sphere's visible points are the observed depth (with noise) and normals; poses near and far from
    # it, with and without a region: the compiled pass does the torch code's float32 arithmetic exactly.
    _needs_numba()
    from posekit.plugins.pose.ppf.refine import consistency_scores

    g = torch.Generator().manual_seed(1)
    mp = torch.nn.functional.normalize(torch.randn(800, 3, generator=g), dim=1) * 40
    mn = torch.nn.functional.normalize(mp, dim=1)
    t0 = torch.tensor([10.0, -5.0, 700.0])
    p, vis = mp + t0, ((mn * (mp + t0)).sum(1) < 0)
    u = torch.round(p[:, 0] / p[:, 2] * CAM.fx + CAM.cx).long()
    v = torch.round(p[:, 1] / p[:, 2] * CAM.fy + CAM.cy).long()
    depth = torch.zeros(CAM.height, CAM.width)
    depth[v[vis], u[vis]] = p[vis, 2] + torch.randn(int(vis.sum()), generator=g)
    x0, y0 = int(u.min()) - 5, int(v.min()) - 5
    h, w = int(v.max()) - y0 + 6, int(u.max()) - x0 + 6
    normals, valid = torch.zeros(h, w, 3), torch.zeros(h, w, dtype=torch.bool)
    normals[v[vis] - y0, u[vis] - x0], valid[v[vis] - y0, u[vis] - x0] = mn[vis], True
    seen = set()
    for trial in range(24):
        region = (torch.rand(h, w, generator=g) < 0.8) if trial % 2 else None
        q = torch.nn.functional.normalize(
            torch.cat([torch.ones(16, 1), torch.randn(16, 3, generator=g) * 0.1 * (trial % 4)], 1), dim=1)
        R = quaternion_to_matrix(q).float()
        t = (t0 + torch.randn(16, 3, generator=g) * (trial % 5)).float()
        args = (R, t, mp, mn, depth, normals, valid, CAM, 3.0)
        expected = consistency_scores(*args, region=region, normals_origin=(x0, y0))
        got = consistency_scores(*args, region=region, normals_origin=(x0, y0), kernels="auto")
        assert torch.equal(got, expected)
        seen.update(round(float(s), 1) for s in expected)
    assert min(seen) <= 0.1 and max(seen) >= 0.8  # the poses cover bad to good scores


@pytest.mark.parametrize("noise", [0.0, 1.5])
def test_compiled_organised_cloud_equals_the_torch_cloud(noise):
    # A drill on a plate (depth jumps, missing depth at the edges, noise): the compiled pass gives the
    # torch code's points, normals and validity bit for bit, for the whole image and for windows,
    # including windows cut at the image border and windows too thin for normals.
    _needs_numba()
    from tests.plugins.pose.conftest import DRILL_POSES, table_scene

    frame, _ = table_scene(ycb_mesh(), DRILL_POSES[0], 200.0, noise=noise)
    depth = torch.from_numpy(np.array(frame.depth)).float()
    depth[100:110, 150:160] = 0.0  # a hole
    for roi in (None, (100, 60, 260, 200), (-5, -5, 40, 30), (CAM.width - 30, CAM.height - 20, CAM.width + 9, CAM.height),
                (50, 50, 53, 90)):
        expected = organised_cloud(depth, CAM, roi)
        got = organised_cloud(depth, CAM, roi, kernels="auto")
        assert torch.equal(got.points, expected.points)
        assert torch.equal(got.normals, expected.normals)
        assert torch.equal(got.valid, expected.valid)
        assert (got.x0, got.y0) == (expected.x0, expected.y0) and torch.equal(got.depth, expected.depth)
        if roi is None:
            assert float(expected.valid.float().mean()) > 0.3  # a real cloud, not an empty one


@pytest.mark.parametrize("max_partners", [0, 25])
def test_compiled_scene_pairs_give_the_torch_pairs(max_partners):
    # The compiled pair search returns the torch code's voting pairs: the same references, alpha bins,
    # buckets (the same float32 features) and, with a partner cap, the same seeded sample.
    _needs_numba()
    from posekit.plugins.pose.ppf.voting import _chunk_pairs, voting_radius

    ppm = PPFModel.build(object_model(1, ycb_mesh()), PPFParams(), use_cache=False)
    g = torch.Generator().manual_seed(0)
    for trial in range(6):
        truth = torch.from_numpy(rot([0.3, 1, 0.1], 25 * trial))
        pts = (ppm.points.double() @ truth.T + torch.tensor([15.0, -10.0, 650.0], dtype=torch.float64)).float()
        pts = pts + torch.randn(pts.shape, generator=g) * 0.5
        nrm = (ppm.normals.double() @ truth.T).float()
        refs = torch.randperm(len(pts), generator=g)[:20]
        got = [_chunk_pairs(ppm, pts, nrm, refs, None, voting_radius(ppm), True, 0, max_partners,
                            torch.Generator().manual_seed(5), compiled=compiled) for compiled in (False, True)]
        assert len(got[0][0]) > 100
        assert all(torch.equal(a, b) for a, b in zip(*got))
