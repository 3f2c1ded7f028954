"""Pose clustering, aware of the object's symmetries."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .geometry import matrix_to_quaternion, quaternion_to_matrix

__all__ = ["Cluster", "cluster_arrays", "cluster_poses", "symmetric_distance"]


@dataclass
class Cluster:
    R: torch.Tensor  # (3, 3)
    t: torch.Tensor  # (3,)
    votes: float
    size: int


def symmetric_distance(R0, t0, R, t, syms):
    """Distances of poses (R, t) (P, ...) to one pose (R0, t0), minimised over symmetries.

    A pose P and P * S (S a symmetry of the object) are the same physical pose.
    Returns the rotation angle (P,) radians, translation distance (P,) mm and the
    symmetry index (P,) that aligns each pose best with (R0, t0).
    """
    A = R0.T @ R  # (P, 3, 3)
    S = syms[:, :3, :3]
    tr = torch.einsum("pij,kji->pk", A, S)  # trace(R0^T R S_k)
    best = tr.argmax(1)
    cos = ((tr.gather(1, best[:, None])[:, 0] - 1.0) / 2.0).clamp(-1.0, 1.0)
    t_aligned = t + (R @ syms[best, :3, 3][..., None])[..., 0]
    return torch.arccos(cos), (t_aligned - t0).norm(dim=1), best


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton products of (..., 4) quaternions (w, x, y, z), broadcasting."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


#: Up to this many (pose, pose, symmetry) products, the closeness of every pair is computed at once.
_ALL_PAIRS = 2_000_000


def _cluster(q_var, t_var, votes, seed, members, best, sign) -> Cluster:
    """The cluster of ``members`` aligned to ``seed`` by their best symmetries ``best`` (quaternion signs ``sign``)."""
    w = votes[members]
    qa = q_var[members, best] * sign[:, None]
    ta = t_var[members, best]
    return Cluster(quaternion_to_matrix((qa * w[:, None]).sum(0)[None])[0], (ta * w[:, None]).sum(0) / w.sum(),
                   float(w.sum()), int(len(members)))


def _cluster_greedy(q_var, t_var, votes, cos_half, dist_thresh, max_clusters) -> list[Cluster]:
    """One seed at a time against the poses still free: (P, K) work per cluster."""
    free = torch.ones(len(votes), dtype=torch.bool, device=votes.device)
    clusters = []
    while len(clusters) < max_clusters:
        idx = torch.nonzero(free).squeeze(1)
        if len(idx) == 0:
            break
        seed = idx[0]
        dots = q_var[idx] @ q_var[seed, 0]  # (p, K): cos(angle / 2) of each symmetric variant to the seed, up to sign
        best = dots.abs().argmax(1)
        rows = torch.arange(len(idx), device=idx.device)
        d_best = dots[rows, best]
        close = (d_best.abs() > cos_half) & ((t_var[idx, best] - t_var[seed, 0]).norm(dim=1) < dist_thresh)
        members = idx[close]
        sign = torch.where(d_best[close] < 0, -1.0, 1.0).to(q_var.dtype)  # q and -q are one rotation
        clusters.append(_cluster(q_var, t_var, votes, seed, members, best[close], sign))
        free[members] = False
    return clusters


def _cluster_all_pairs(q_var, t_var, votes, cos_half, dist_thresh, max_clusters) -> list[Cluster]:
    """Closeness of every pair of poses at once (few poses); the greedy pass then runs on a small bool matrix."""
    P = len(votes)
    dots = torch.einsum("jkc,ic->ijk", q_var, q_var[:, 0])  # (P, P, K)
    best = dots.abs().argmax(2)
    d_best = torch.gather(dots, 2, best[..., None])[..., 0]
    cols = torch.arange(P, device=votes.device)
    t_best = t_var[cols[None, :], best]  # (P, P, 3)
    close = (d_best.abs() > cos_half) & ((t_best - t_var[:, 0][:, None]).norm(dim=2) < dist_thresh)
    close_np = close.cpu().numpy()
    free = np.ones(P, bool)
    ids, seeds, mem = [], [], []
    while len(seeds) < max_clusters and free.any():
        seed = int(np.argmax(free))
        members = np.flatnonzero(close_np[seed] & free)
        free[members] = False
        ids.append(np.full(len(members), len(seeds)))
        seeds.append(np.full(len(members), seed))
        mem.append(members)
    dev = votes.device
    ids_t, seed_t, m = (torch.from_numpy(np.concatenate(a)).to(dev) for a in (ids, seeds, mem))
    sign = torch.where(d_best[seed_t, m] < 0, -1.0, 1.0).to(q_var.dtype)  # q and -q are one rotation
    return _weighted_means(q_var, t_var, votes, m, ids_t, best[seed_t, m], sign, len(seeds))


def _cluster_compiled(R, t, votes, syms, dist_thresh, angle_thresh_deg, max_clusters):
    """Variants, greedy assignment and means in one compiled float64 pass (``_numba.cluster_full``):
    R, t (in the poses' dtype), votes and sizes of the clusters, most votes first (ties in seeding order)."""
    from ._numba import cluster_full

    dt = R.dtype
    Rm, tm, w, sizes = cluster_full(R.detach().to(torch.float64).contiguous().numpy(),
                                    t.detach().to(torch.float64).contiguous().numpy(),
                                    votes.detach().to(torch.float64).contiguous().numpy(),
                                    syms.detach().to(torch.float64).contiguous().numpy(),
                                    math.cos(math.radians(angle_thresh_deg) / 2.0), float(dist_thresh), int(max_clusters))
    rank = np.argsort(-w, kind="stable")
    return torch.from_numpy(Rm[rank]).to(dt), torch.from_numpy(tm[rank]).to(dt), w[rank], sizes[rank]


def _weighted_means(q_var, t_var, votes, m, ids, best, sign, n_clusters: int) -> list[Cluster]:
    """Clusters from an assignment: pose ``m[i]`` joins cluster ``ids[i]`` through its variant ``best[i]``
    (quaternion sign ``sign[i]``); vote-weighted mean rotation and translation of each."""
    dev = votes.device
    w = votes[m]
    q_sum = torch.zeros(n_clusters, 4, dtype=q_var.dtype, device=dev).index_add_(
        0, ids, q_var[m, best] * (sign * w)[:, None])
    t_sum = torch.zeros(n_clusters, 3, dtype=t_var.dtype, device=dev).index_add_(0, ids, t_var[m, best] * w[:, None])
    w_sum = torch.zeros(n_clusters, dtype=votes.dtype, device=dev).index_add_(0, ids, w)
    sizes = torch.bincount(ids, minlength=n_clusters).tolist()
    Rm = quaternion_to_matrix(q_sum)
    tm = t_sum / w_sum[:, None]
    return [Cluster(Rm[c], tm[c], float(v), sizes[c]) for c, v in enumerate(w_sum.tolist())]


def cluster_poses(
    R: torch.Tensor,
    t: torch.Tensor,
    votes: torch.Tensor,
    syms: torch.Tensor,
    *,
    dist_thresh: float,
    angle_thresh_deg: float = 18.0,
    max_clusters: int = 30,
    max_poses: int = 4000,
    kernel: bool = False,
) -> list[Cluster]:
    """Greedy clustering: the best remaining pose seeds a cluster of all poses near it.

    Poses are compared up to the symmetries ``syms`` (K, 4, 4); members are
    aligned to the seed through their best symmetry, then averaged (translation
    vote-weighted mean; rotation the normalised vote-weighted mean of
    sign-aligned quaternions). Clusters are returned by summed votes.

    Every pose's symmetric variants are computed once, as quaternions
    ``q(R S_k) = q(R) q(S_k)`` and translations ``t + R s_k``: each cluster then
    costs one (P, K) product against its seed. ``kernel``: on the CPU, variants, the
    greedy assignment and the means run as one compiled float64 pass (``_numba.cluster_full``), the same rule.
    """
    if len(votes) == 0:
        return []
    order = torch.argsort(votes, descending=True)[:max_poses]
    R, t, votes = R[order], t[order], votes[order]
    dt = R.dtype
    if kernel and R.device.type == "cpu":
        Rt, tt, w, sizes = _cluster_compiled(R, t, votes, syms, dist_thresh, angle_thresh_deg, max_clusters)
        return [Cluster(Rt[c], tt[c], float(w[c]), int(sizes[c])) for c in range(len(w))]
    syms = syms.to(dt)
    q_var = _quat_mul(matrix_to_quaternion(R)[:, None], matrix_to_quaternion(syms[:, :3, :3])[None])  # (P, K, 4)
    t_var = t[:, None] + (R[:, None] @ syms[None, :, :3, 3, None])[..., 0]  # (P, K, 3)
    cos_half = math.cos(math.radians(angle_thresh_deg) / 2.0)
    P, K = q_var.shape[:2]
    if P * P * K <= _ALL_PAIRS:
        clusters = _cluster_all_pairs(q_var, t_var, votes, cos_half, dist_thresh, max_clusters)
    else:
        clusters = _cluster_greedy(q_var, t_var, votes, cos_half, dist_thresh, max_clusters)
    clusters.sort(key=lambda c: -c.votes)
    return clusters


def cluster_arrays(
    R: torch.Tensor,
    t: torch.Tensor,
    votes: torch.Tensor,
    syms: torch.Tensor,
    *,
    dist_thresh: float,
    angle_thresh_deg: float = 18.0,
    max_clusters: int = 30,
    max_poses: int = 4000,
    kernel: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`cluster_poses` as arrays: the clusters' R (k, 3, 3), t (k, 3) and float64 votes (k,), in its order.

    The compiled pass's clusters go straight into the arrays (no :class:`Cluster` per cluster).
    """
    if kernel and R.device.type == "cpu" and len(votes):
        order = torch.argsort(votes, descending=True)[:max_poses]
        Rt, tt, w, _ = _cluster_compiled(R[order], t[order], votes[order], syms, dist_thresh, angle_thresh_deg,
                                         max_clusters)
        return Rt, tt, torch.from_numpy(w)
    clusters = cluster_poses(R, t, votes, syms, dist_thresh=dist_thresh, angle_thresh_deg=angle_thresh_deg,
                             max_clusters=max_clusters, max_poses=max_poses, kernel=kernel)
    if not clusters:
        return R[:0], t[:0], torch.zeros(0, dtype=torch.float64, device=R.device)
    return (torch.stack([c.R for c in clusters]), torch.stack([c.t for c in clusters]),
            torch.tensor([c.votes for c in clusters], dtype=torch.float64, device=R.device))
