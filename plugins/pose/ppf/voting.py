"""Voting: scene pairs look up model pairs with the same feature and vote for (m_r, alpha)."""
from __future__ import annotations

import math

import torch

from .geometry import align_to_x, rot_x
from .model import PPFModel, alpha_angle, planar_pairs, quantise_features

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
    chunk: int = 32,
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
        chunk: reference points voted at once (bounds memory).
        dedupe: a reference point votes once per (feature key, scene alpha bin),
            so that repeated structure (planes) does not swamp the accumulator.
        max_bucket: if > 0, a scene pair votes with at most this many model pairs of
            its bucket (a uniform sample: buckets are shuffled at build time), each
            vote weighted by bucket size / sample size so that the expected
            accumulator is unchanged. Bounds the cost of the huge buckets of planar
            pairs (boxes on tables) that otherwise dominate full-scene voting.
        max_partners: if > 0, each reference point pairs with a random sample of
            about this many of its neighbours within the diameter (seeded).

    Returns:
        R (P, 3, 3), t (P, 3) object-to-camera poses and their votes (P,) float.
    """
    dev = points.device
    n_alpha = model.params.alpha_bins
    n_model = len(model.points)
    two_pi = 2.0 * math.pi
    radius = 1.05 * model.diameter
    out_R, out_t, out_v = [], [], []
    gen = torch.Generator().manual_seed(seed)
    for start in range(0, len(ref_index), chunk):
        refs = ref_index[start:start + chunk]
        c = len(refs)
        d = torch.cdist(points[refs], points)  # (c, S)
        near = (d <= radius) & (d > 0)
        if max_partners > 0:
            n_near = near.sum(1, keepdim=True).clamp_min(1)
            keep_p = (max_partners / n_near.float()).clamp(max=1.0)
            draw = torch.rand(near.shape, generator=gen).to(dev)
            near &= draw < keep_p
        r_local, j = torch.nonzero(near, as_tuple=True)
        if len(j) == 0:
            continue
        ref_pts, ref_nrm = points[refs], normals[refs]
        key, raw = quantise_features(ref_pts[r_local], ref_nrm[r_local], points[j], normals[j],
                                     model.dist_step, model.angle_step, model.n_angle)
        ok = (raw[:, 0] < model.n_dist) & ~planar_pairs(raw, model.angle_step, model.params.skip_planar_deg)
        r_local, j, key = r_local[ok], j[ok], key[ok]
        R_s = align_to_x(ref_nrm)  # (c, 3, 3)
        theta_s = alpha_angle(ref_pts[r_local], R_s[r_local], points[j])
        a_s = torch.floor((theta_s + math.pi) / two_pi * n_alpha).long().clamp(0, n_alpha - 1)
        if dedupe:
            combo = (r_local * model.n_keys + key) * n_alpha + a_s
            uniq, inv = torch.unique(combo, return_inverse=True)
            first = torch.full((len(uniq),), len(combo), dtype=torch.int64, device=dev)
            first = first.scatter_reduce(0, inv, torch.arange(len(combo), device=dev), reduce="amin")
            r_local, key, a_s = r_local[first], key[first], a_s[first]
        # Accumulator over (ref, m_r, a_s - a_m + n_alpha): one add per vote, no modulo;
        # the two halves of the doubled alpha axis are folded afterwards.
        pair_base = r_local * (n_model * 2 * n_alpha) + a_s
        lo = model.offsets[key]
        count = model.offsets[key + 1] - lo
        nz = count > 0
        lo, count, pair_base = lo[nz], count[nz], pair_base[nz]
        weight = None
        if max_bucket > 0 and bool((count > max_bucket).any()):
            capped = count.clamp_max(max_bucket)
            weight = count.float() / capped.float()
            count = capped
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
            if weight is None:
                acc += torch.bincount(flat, minlength=acc.numel()).float()
            else:
                w = torch.repeat_interleave(weight[a:b], count[a:b])
                acc += torch.bincount(flat, weights=w, minlength=acc.numel()).float()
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
