"""Point pair features of reference points against partners, pair by pair or as dense matrices.

For a reference r and a partner j: ``d = p_j - p_r``, ``|d|``, the angles
``angle(n_r, d)``, ``angle(n_j, d)``, ``angle(n_r, n_j)``, and the angle
``theta_rj`` of the partner about +x once the reference is moved to the origin
with its normal on +x. Angles are ``atan2(sin, cos)`` with ``sin`` from the
Lagrange identity, robust near 0 and pi. :func:`pair_features` computes them
pair by pair (the scene's listed pairs), :func:`dense_pair_features` for every
pair of two sets with matrix products (the model table); both from the
differences ``p_j - p_r``, so they agree to float rounding.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["PairFeatures", "PairGeometry", "pair_geometry", "dense_pair_geometry", "pair_features",
           "dense_pair_features", "feature_key", "planar", "alpha_bin", "dot3", "sqrt_rounded"]


@dataclass
class PairFeatures:
    """Same-shaped tensors: distance (mm), the three angles (rad), and theta (rad)."""

    dist: torch.Tensor
    a1: torch.Tensor
    a2: torch.Tensor
    a3: torch.Tensor
    theta: torch.Tensor


@dataclass
class PairGeometry:
    """What the features are made of, before any angle is taken (same-shaped tensors).

    Attributes:
        dist: |d| (mm); c1, c2, c3: cos(n_r, d), cos(n_j, d), cos(n_r, n_j);
        y, z: coordinates of d in the plane normal to n_r (the reference's frame).
    """

    dist: torch.Tensor
    c1: torch.Tensor
    c2: torch.Tensor
    c3: torch.Tensor
    y: torch.Tensor
    z: torch.Tensor

    def take(self, idx: torch.Tensor) -> PairGeometry:
        """The pairs at flat indices ``idx`` (1-D)."""
        return PairGeometry(*(torch.index_select(v.reshape(-1), 0, idx)
                              for v in (self.dist, self.c1, self.c2, self.c3, self.y, self.z)))

    def features(self) -> PairFeatures:
        theta = torch.atan2(self.z.double(), self.y.double()).to(self.z.dtype)
        return PairFeatures(self.dist, _angle(self.c1), _angle(self.c2), _angle(self.c3), theta)


def _angle(cos: torch.Tensor) -> torch.Tensor:
    # The square root and atan2 in float64, rounded once: the same float32 angle as the compiled CPU pass
    # (``_numba.pair_keys``) wherever two libraries' float64 atan2 agree to float32, i.e. all but never.
    cos = cos.clamp(-1.0, 1.0)
    sin2 = (1.0 - cos * cos).clamp_min(0.0)
    return torch.atan2(torch.sqrt(sin2.double()), cos.double()).to(cos.dtype)


def dot3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a . b of broadcast (..., 3) tensors, term by term (no fused or reordered sum): the compiled CPU
    passes of ``_numba`` add in the same order, so they round alike."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def sqrt_rounded(x: torch.Tensor) -> torch.Tensor:
    """The correctly rounded square root in ``x``'s dtype (torch's own float32 one may be off by an ulp on the
    CPU; the compiled passes round a float64 root)."""
    return torch.sqrt(x.double()).to(x.dtype)


def pair_geometry(ref_p, ref_n, ref_R, P, N) -> PairGeometry:
    """:class:`PairGeometry` of pairs (reference, partner), pair by pair ((K, 3) arguments).

    Args:
        ref_p, ref_n: (K, 3) reference points (mm) and unit normals.
        ref_R: (K, 3, 3) rotations taking each reference normal onto +x.
        P, N: (K, 3) partner points and unit normals.
    """
    d = P - ref_p
    dist = sqrt_rounded(dot3(d, d))
    inv = 1.0 / dist.clamp_min(1e-9)
    return PairGeometry(dist, dot3(ref_n, d) * inv, dot3(N, d) * inv, dot3(ref_n, N),
                        dot3(ref_R[:, 1, :], d), dot3(ref_R[:, 2, :], d))


def dense_pair_geometry(ref_p, ref_n, ref_R, P, N) -> PairGeometry:
    """(c, S) :class:`PairGeometry` of every (reference, partner) pair, as matrix products.

    Args:
        ref_p, ref_n: (c, 3) reference points (mm) and unit normals.
        ref_R: (c, 3, 3) rotations taking each reference normal onto +x.
        P, N: (S, 3) partner points and unit normals.
    """
    d = P[None] - ref_p[:, None]  # (c, S, 3)
    dist = d.norm(dim=-1)
    inv = 1.0 / dist.clamp_min(1e-9)
    # One batched product gives n_r . d and the two in-plane coordinates of d.
    proj = d @ torch.stack([ref_n, ref_R[:, 1, :], ref_R[:, 2, :]], 2)  # (c, S, 3)
    return PairGeometry(dist, proj[..., 0] * inv, torch.einsum("csk,sk->cs", d, N) * inv, ref_n @ N.T,
                        proj[..., 1], proj[..., 2])


def pair_features(ref_p, ref_n, ref_R, P, N) -> PairFeatures:
    """Features of pairs (reference, partner), pair by pair ((K, 3) arguments, see :func:`pair_geometry`)."""
    return pair_geometry(ref_p, ref_n, ref_R, P, N).features()


def dense_pair_features(ref_p, ref_n, ref_R, P, N) -> PairFeatures:
    """(c, S) features of every (reference, partner) pair (see :func:`dense_pair_geometry`)."""
    return dense_pair_geometry(ref_p, ref_n, ref_R, P, N).features()


def feature_key(f: PairFeatures, dist_step: float, angle_step: float, n_angle: int) -> torch.Tensor:
    """Integer keys ((d * A + a1) * A + a2) * A + a3 of quantised features (same shape), int64.

    The bins are computed in floating point (exact: keys stay far below 2^24) and
    converted once.
    """
    top = float(n_angle - 1)
    q1 = torch.floor(f.a1 / angle_step).clamp_(0.0, top)
    q2 = torch.floor(f.a2 / angle_step).clamp_(0.0, top)
    q3 = torch.floor(f.a3 / angle_step).clamp_(0.0, top)
    key = torch.floor(f.dist / dist_step) * n_angle + q1
    key = (key * n_angle + q2) * n_angle + q3
    return key.long()


def planar(f: PairFeatures | PairGeometry, tol_deg: float) -> torch.Tensor:
    """Near-coplanar pairs: both normals within ``tol_deg`` of perpendicular to d, and of each other.

    On a :class:`PairGeometry` the same test runs on the cosines (|cos| < sin(tol),
    cos > cos(tol)), so coplanar pairs are dropped before any angle is computed.
    """
    if tol_deg <= 0:
        return torch.zeros_like(f.dist, dtype=torch.bool)
    tol = math.radians(tol_deg)
    if isinstance(f, PairGeometry):
        s, c = math.sin(tol), math.cos(tol)
        return (f.c1.abs() < s) & (f.c2.abs() < s) & (f.c3 > c)
    half = math.pi / 2
    return ((f.a1 - half).abs() < tol) & ((f.a2 - half).abs() < tol) & (f.a3 < tol)


def alpha_bin(theta: torch.Tensor, n_alpha: int) -> torch.Tensor:
    """Bin of an angle in [-pi, pi] among ``n_alpha`` equal bins."""
    return torch.floor((theta + math.pi) / (2.0 * math.pi) * n_alpha).long().clamp(0, n_alpha - 1)
