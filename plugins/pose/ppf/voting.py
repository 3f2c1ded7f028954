"""Voting: scene pairs look up model pairs with the same feature and vote for (m_r, alpha)."""
from __future__ import annotations

import math

import torch

from .geometry import align_to_x, rot_x
from .features import PairFeatures, alpha_bin, dense_pair_features, feature_key, planar
from .model import PPFModel

__all__ = ["vote"]


def _expand_ranges(start: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """Concatenation of the index ranges [start_i, start_i + count_i), all counts > 0.

    One cumulative sum over per-element increments: 1 inside a range, a jump at
    each range's first element.
    """
    total = int(count.sum())
    first = torch.cumsum(count, 0) - count
    inc = torch.ones(total, dtype=torch.int64, device=count.device)
    inc[first[1:]] = start[1:] - (start[:-1] + count[:-1] - 1)
    inc[0] = start[0]
    return torch.cumsum(inc, 0)


def vote(
    model: PPFModel,
    points: torch.Tensor,
    normals: torch.Tensor,
    ref_index: torch.Tensor,
    *,
    peaks_per_ref: int = 3,
    chunk: int = 0,
    dedupe: bool = True,
    max_bucket: int = 0,
    max_partners: int = 0,
    seed: int = 0,
    max_votes_per_chunk: int = 12_000_000,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Vote for every reference point and return its best (m_r, alpha) peaks as poses.

    Args:
        model: the model description (same device as the points).
        points, normals: (S, 3) sampled scene points (mm) and unit normals.
        ref_index: (R,) indices of the reference points into ``points``.
        peaks_per_ref: local maxima kept per reference point.
        chunk: reference points voted at once (bounds memory); 0 = default (48).
        dedupe: a reference point votes once per (feature key, scene alpha bin),
            so that repeated structure (planes) does not swamp the accumulator.
        max_bucket: if > 0, scene pairs whose feature matches more than this many
            model pairs do not vote: such common features say little about the pose
            and cost the most (see PPFParams on coplanar pairs).
        max_partners: if > 0, each reference point pairs with a random sample of
            about this many of its neighbours within the diameter (seeded).

    Returns:
        R (P, 3, 3), t (P, 3) object-to-camera poses and their votes (P,) float.
    """
    dev = points.device
    n_alpha = model.params.alpha_bins
    n_model = len(model.points)
    two_pi = 2.0 * math.pi
    radius = min(1.05 * model.diameter, model.n_dist * model.dist_step)
    out_R, out_t, out_v = [], [], []
    gen = torch.Generator().manual_seed(seed)
    # Spatially sorted reference points make each chunk compact, so that only the
    # scene points near the chunk (its box grown by the radius) are partners.
    cell = torch.floor(points[ref_index] / radius).long()
    cell -= cell.min(0).values
    span = cell.max(0).values + 1
    ref_index = ref_index[torch.argsort((cell[:, 0] * span[1] + cell[:, 1]) * span[2] + cell[:, 2], stable=True)]
    if chunk <= 0:
        chunk = 48
    for start in range(0, len(ref_index), chunk):
        refs = ref_index[start:start + chunk]
        ref_pts, ref_nrm = points[refs], normals[refs]
        lo_box = ref_pts.min(0).values - radius
        hi_box = ref_pts.max(0).values + radius
        sel = torch.nonzero(((points >= lo_box) & (points <= hi_box)).all(1)).squeeze(1)
        R_s = align_to_x(ref_nrm)  # (c, 3, 3)
        f = dense_pair_features(ref_pts, ref_nrm, R_s, points[sel], normals[sel])
        ok = (f.dist < radius) & (f.dist > 0) & ~planar(f, model.params.skip_planar_deg)
        if max_partners > 0:
            # A random sample of about max_partners informative partners per reference point.
            n_ok = ok.sum(1, keepdim=True).clamp_min(1)
            keep_p = (max_partners / n_ok.float()).clamp(max=1.0)
            ok &= torch.rand(ok.shape, generator=gen).to(dev) < keep_p
        r_local, j = torch.nonzero(ok, as_tuple=True)
        if len(j) == 0:
            continue
        sub = PairFeatures(f.dist[r_local, j], f.a1[r_local, j], f.a2[r_local, j], f.a3[r_local, j], f.theta[r_local, j])
        key = feature_key(sub, model.dist_step, model.angle_step, model.n_angle)
        a_s = alpha_bin(sub.theta, n_alpha)
        del f
        inside = key < model.n_keys  # a distance within float rounding of the table's last bin
        if not bool(inside.all()):
            r_local, key, a_s = r_local[inside], key[inside], a_s[inside]
        if dedupe:
            combo = (r_local * model.n_keys + key) * n_alpha + a_s
            uniq, inv = torch.unique(combo, return_inverse=True)
            first = torch.full((len(uniq),), len(combo), dtype=torch.int64, device=dev)
            first = first.scatter_reduce(0, inv, torch.arange(len(combo), device=dev), reduce="amin")
            r_local, key, a_s = r_local[first], key[first], a_s[first]
        # Only reference points with at least one vote get an accumulator (on tables
        # and walls most have none once coplanar pairs are skipped).
        lo = model.offsets[key]
        count = model.offsets[key + 1] - lo
        nz = count > 0
        if max_bucket > 0:
            nz &= count <= max_bucket
        lo, count, r_local, a_s = lo[nz], count[nz], r_local[nz], a_s[nz]
        if len(count) == 0:
            continue
        active, r_local = torch.unique(r_local, return_inverse=True)
        refs, ref_pts, R_s = refs[active], ref_pts[active], R_s[active]
        c = len(active)
        # Accumulator over (ref, m_r, a_s - a_m + n_alpha): one add per vote, no modulo;
        # the two halves of the doubled alpha axis are folded afterwards.
        pair_base = r_local * (n_model * 2 * n_alpha) + a_s
        acc = torch.zeros(c * n_model * 2 * n_alpha, dtype=torch.float32, device=dev)
        csum = torch.cumsum(count, 0)
        total = int(csum[-1]) if len(csum) else 0
        bounds = [0]
        for cut in range(max_votes_per_chunk, total, max_votes_per_chunk):
            bounds.append(int(torch.searchsorted(csum, torch.tensor(cut, device=dev))))
        bounds.append(len(count))
        for a, b in zip(bounds[:-1], bounds[1:]):  # bounded expansion size
            if b <= a:
                continue
            entry = _expand_ranges(lo[a:b], count[a:b])
            flat = torch.repeat_interleave(pair_base[a:b], count[a:b]) + model.entry_code[entry]
            acc += torch.bincount(flat, minlength=acc.numel()).float()
        acc = acc.view(c, n_model, 2 * n_alpha)
        acc = acc[..., :n_alpha] + acc[..., n_alpha:]
        # Neighbouring alpha bins share a peak (quantisation error): 3-bin circular window.
        smooth = acc + torch.roll(acc, 1, 2) + torch.roll(acc, -1, 2)
        is_max = (smooth >= torch.roll(smooth, 1, 2)) & (smooth >= torch.roll(smooth, -1, 2))
        smooth = torch.where(is_max, smooth, torch.zeros_like(smooth)).view(c, -1)
        k = min(peaks_per_ref, smooth.shape[1])
        val, idx = torch.topk(smooth, k, dim=1)
        m_r = idx // n_alpha
        # Bin b holds a_s - a_m = b (mod n): alpha = theta_s - theta_m ~ b bin widths.
        alpha = (idx % n_alpha).float() * (two_pi / n_alpha)
        # pose = T_s^-1 R_x(alpha) T_m :  R = R_s^T R_x(alpha) R_m,  t = s_r - R m_r
        R = R_s.transpose(1, 2)[:, None] @ rot_x(alpha) @ model.ref_R[m_r]
        t = ref_pts[:, None, :] - (R @ model.points[m_r][..., None])[..., 0]
        keep = val > 0
        out_R.append(R[keep])
        out_t.append(t[keep])
        out_v.append(val[keep])
    if not out_R:
        empty = torch.zeros(0, device=dev)
        return empty.view(0, 3, 3), empty.view(0, 3), empty
    return torch.cat(out_R), torch.cat(out_t), torch.cat(out_v)
