"""Small batched rotation utilities (torch, any device)."""
from __future__ import annotations

import torch

__all__ = ["angle_between", "align_to_x", "rot_x", "matrix_to_quaternion", "quaternion_to_matrix", "rigid"]


def angle_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle in [0, pi] between (..., 3) vectors, via atan2 (robust near 0 and pi)."""
    cross = torch.linalg.cross(a, b, dim=-1).norm(dim=-1)
    dot = (a * b).sum(-1)
    return torch.atan2(cross, dot)


def align_to_x(n: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations taking the unit vectors ``n`` (..., 3) onto +x.

    Rodrigues' formula for the rotation from n to e_x; antiparallel normals
    (n close to -x) take the rotation by pi about z.
    """
    x = torch.zeros_like(n)
    x[..., 0] = 1.0
    v = torch.linalg.cross(n, x, dim=-1)
    c = n[..., 0]
    vx = torch.zeros(n.shape[:-1] + (3, 3), dtype=n.dtype, device=n.device)
    vx[..., 0, 1], vx[..., 0, 2] = -v[..., 2], v[..., 1]
    vx[..., 1, 0], vx[..., 1, 2] = v[..., 2], -v[..., 0]
    vx[..., 2, 0], vx[..., 2, 1] = -v[..., 1], v[..., 0]
    eye = torch.eye(3, dtype=n.dtype, device=n.device).expand_as(vx)
    safe = (1.0 + c).clamp_min(1e-9)
    R = eye + vx + (vx @ vx) / safe[..., None, None]
    flip = c < -1.0 + 1e-6
    if flip.any():
        rz = torch.tensor([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]], dtype=n.dtype, device=n.device)
        R = torch.where(flip[..., None, None], rz.expand_as(R), R)
    return R


def rot_x(angle: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations about +x by ``angle`` radians."""
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    return torch.stack([o, z, z, z, c, -s, z, s, c], dim=-1).reshape(angle.shape + (3, 3))


def rigid(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) homogeneous matrices from (..., 3, 3) and (..., 3)."""
    T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions (w, x, y, z) of (..., 3, 3) rotations (Shepperd's method)."""
    m = R
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack([
        torch.stack([1 + t, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - t, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - t, m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - t], -1),
    ], dim=-2)  # (..., 4 candidates, 4)
    diag = torch.stack([t, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations of (..., 4) quaternions (w, x, y, z); normalises first."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))
