"""Pose clustering, aware of the object's symmetries."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .geometry import matrix_to_quaternion, quaternion_to_matrix

__all__ = ["Cluster", "cluster_poses", "symmetric_distance"]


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
) -> list[Cluster]:
    """Greedy clustering: the best remaining pose seeds a cluster of all poses near it.

    Poses are compared up to the symmetries ``syms`` (K, 4, 4); members are
    aligned to the seed through their best symmetry, then averaged (translation
    vote-weighted mean; rotation the normalised vote-weighted mean of
    sign-aligned quaternions). Clusters are returned by summed votes.
    """
    if len(votes) == 0:
        return []
    order = torch.argsort(votes, descending=True)[:max_poses]
    R, t, votes = R[order], t[order], votes[order]
    angle_thresh = math.radians(angle_thresh_deg)
    free = torch.ones(len(votes), dtype=torch.bool, device=votes.device)
    clusters = []
    S = syms[:, :3, :3]
    s_t = syms[:, :3, 3]
    while len(clusters) < max_clusters and bool(free.any()):
        seed = int(torch.nonzero(free)[0])
        idx = torch.nonzero(free).squeeze(1)
        ang, dist, best = symmetric_distance(R[seed], t[seed], R[idx], t[idx], syms)
        close = (ang < angle_thresh) & (dist < dist_thresh)
        members = idx[close]
        w = votes[members]
        Ra = R[members] @ S[best[close]]
        ta = t[members] + (R[members] @ s_t[best[close]][..., None])[..., 0]
        q = matrix_to_quaternion(Ra)
        q0 = matrix_to_quaternion(R[seed][None])[0]
        q = torch.where(((q * q0).sum(1) < 0)[:, None], -q, q)
        q_mean = (q * w[:, None]).sum(0)
        clusters.append(Cluster(
            quaternion_to_matrix(q_mean[None])[0],
            (ta * w[:, None]).sum(0) / w.sum(),
            float(w.sum()),
            int(len(members)),
        ))
        free[members] = False
    clusters.sort(key=lambda c: -c.votes)
    return clusters
