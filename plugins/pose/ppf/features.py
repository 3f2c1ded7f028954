"""Point pair features of reference points against partners, pair by pair or as dense matrices.

For a reference r and a partner j: ``d = p_j - p_r``, ``|d|``, the angles
``angle(n_r, d)``, ``angle(n_j, d)``, ``angle(n_r, n_j)``, and the angle
``theta_rj`` of the partner about +x once the reference is moved to the origin
with its normal on +x. Angles are ``atan2(sin, cos)`` with ``sin`` from the
Lagrange identity, robust near 0 and pi. :func:`pair_features` broadcasts, so
the model table (every pair), the scene's listed pairs and the dense matrices
all go through the same arithmetic: equal geometry always gets equal keys.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["PairFeatures", "pair_features", "dense_pair_features", "feature_key", "planar", "alpha_bin"]


@dataclass
class PairFeatures:
    """Same-shaped tensors: distance (mm), the three angles (rad), and theta (rad)."""

    dist: torch.Tensor
    a1: torch.Tensor
    a2: torch.Tensor
    a3: torch.Tensor
    theta: torch.Tensor


def _angle(cos: torch.Tensor) -> torch.Tensor:
    cos = cos.clamp(-1.0, 1.0)
    return torch.atan2(torch.sqrt((1.0 - cos * cos).clamp_min(0.0)), cos)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def pair_features(ref_p, ref_n, ref_R, P, N) -> PairFeatures:
    """Features of pairs (reference, partner); the arguments broadcast against each other.

    Args:
        ref_p, ref_n: (..., 3) reference points (mm) and unit normals.
        ref_R: (..., 3, 3) rotations taking each reference normal onto +x.
        P, N: (..., 3) partner points and unit normals.

    Returns:
        :class:`PairFeatures` of the broadcast shape (without the last axis).
    """
    d = P - ref_p
    dist = torch.sqrt(_dot(d, d))
    inv = 1.0 / dist.clamp_min(1e-9)
    c1 = _dot(ref_n, d) * inv
    c2 = _dot(N, d) * inv
    c3 = _dot(ref_n, N)
    y = _dot(ref_R[..., 1, :], d)
    z = _dot(ref_R[..., 2, :], d)
    return PairFeatures(dist, _angle(c1), _angle(c2), _angle(c3), torch.atan2(z, y))


def dense_pair_features(ref_p, ref_n, ref_R, P, N) -> PairFeatures:
    """(c, S) features of every (reference, partner) pair.

    Args:
        ref_p, ref_n: (c, 3) reference points (mm) and unit normals.
        ref_R: (c, 3, 3) rotations taking each reference normal onto +x.
        P, N: (S, 3) partner points and unit normals.
    """
    return pair_features(ref_p[:, None], ref_n[:, None], ref_R[:, None], P[None], N[None])


def feature_key(f: PairFeatures, dist_step: float, angle_step: float, n_angle: int) -> torch.Tensor:
    """Integer keys ((d * A + a1) * A + a2) * A + a3 of quantised features (same shape)."""
    qd = torch.floor(f.dist / dist_step).long()
    q1 = torch.floor(f.a1 / angle_step).long().clamp(0, n_angle - 1)
    q2 = torch.floor(f.a2 / angle_step).long().clamp(0, n_angle - 1)
    q3 = torch.floor(f.a3 / angle_step).long().clamp(0, n_angle - 1)
    return ((qd * n_angle + q1) * n_angle + q2) * n_angle + q3


def planar(f: PairFeatures, tol_deg: float) -> torch.Tensor:
    """Near-coplanar pairs: both normals near perpendicular to d, and near parallel."""
    if tol_deg <= 0:
        return torch.zeros_like(f.dist, dtype=torch.bool)
    tol = math.radians(tol_deg)
    half = math.pi / 2
    return ((f.a1 - half).abs() < tol) & ((f.a2 - half).abs() < tol) & (f.a3 < tol)


def alpha_bin(theta: torch.Tensor, n_alpha: int) -> torch.Tensor:
    """Bin of an angle in [-pi, pi] among ``n_alpha`` equal bins."""
    return torch.floor((theta + math.pi) / (2.0 * math.pi) * n_alpha).long().clamp(0, n_alpha - 1)
