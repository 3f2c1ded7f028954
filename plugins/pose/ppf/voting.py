"""Voting: scene pairs look up model pairs with the same feature and vote for (m_r, alpha).

For a chunk of reference points at a time: their partners within the voting
radius come from a voxel hash (:class:`~.neighbours.VoxelHash`, no all-pairs
matrix), the features of those pairs are quantised into keys, each key's
bucket of model pairs is read from the model's CSR table, and every model pair
adds one vote to an int32 accumulator over (reference, model point, alpha).
The best few local maxima of each reference's accumulator become poses.
"""
from __future__ import annotations

import math
from collections.abc import MutableMapping

import numpy as np
import torch

from .features import alpha_bin, dot3, feature_key, pair_geometry, planar
from .geometry import align_to_x, rot_x
from .kernels import align_to_x_cpu, use_kernels, vote_peaks_cpu, vote_poses_cpu
from .model import PPFModel
from .neighbours import VoxelHash

__all__ = ["vote", "vote_accumulator", "voting_radius", "radius_pairs"]

#: Below this many (reference, point) combinations, partners come from dense distances, not a voxel hash.
_DENSE_PAIRS = 1_000_000


def voting_radius(model: PPFModel) -> float:
    """Partners farther than this (mm) from their reference point do not vote: the model's extent."""
    return min(1.05 * model.diameter, model.n_dist * model.dist_step)


class _Clock:
    """Adds elapsed seconds per stage to ``timings`` (a no-op without it); synchronises CUDA first."""

    def __init__(self, timings: MutableMapping[str, float] | None, device: torch.device) -> None:
        from . import estimator

        self.timings, self.cuda = timings, device.type == "cuda"
        self.clock = estimator.CLOCK
        self.t = self.clock()

    def lap(self, stage: str) -> None:
        if self.timings is None:
            return
        if self.cuda:
            torch.cuda.synchronize()
        now = self.clock()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.t
        self.t = now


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
    max_votes_per_chunk: int = 8_000_000,
    max_accumulator: int = 8_000_000,
    grid: VoxelHash | None = None,
    timings: MutableMapping[str, float] | None = None,
    kernels: str = "torch",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Vote for every reference point and return its best (m_r, alpha) peaks as poses.

    Args:
        model: the model description (same device as the points).
        points, normals: (S, 3) sampled scene points (mm) and unit normals.
        ref_index: (R,) indices of the reference points into ``points``.
        peaks_per_ref: local maxima kept per reference point.
        chunk: reference points voted at once; 0 = as many as ``max_accumulator`` allows.
        dedupe: a reference point votes once per (feature key, scene alpha bin),
            so that repeated structure (planes) does not swamp the accumulator.
        max_bucket: if > 0, scene pairs whose feature matches more than this many
            model pairs do not vote: such common features say little about the pose
            and cost the most (see PPFParams on coplanar pairs).
        max_partners: if > 0, each reference point pairs with a random sample of
            about this many of its informative neighbours within the radius (seeded).
        max_votes_per_chunk: votes expanded at once (bounds memory).
        max_accumulator: accumulator cells per chunk (bounds memory).
        grid: a :class:`VoxelHash` of ``points`` with cell :func:`voting_radius` (built if None
            and the problem is large).
        timings: if given, seconds are added under "vote" and "peaks".
        kernels: "auto": on the CPU (numba importing), compiled passes per chunk: the references'
            frames, the pairs of a dense search, the votes and peaks (:func:`.kernels.vote_peaks_cpu`;
            the same peaks, up to the order of equal vote counts) and, for float32 points, the
            peaks' poses (:func:`.kernels.vote_poses_cpu`); "torch": torch code only.

    Returns:
        R (P, 3, 3), t (P, 3) object-to-camera poses and their votes (P,) float.
    """
    dev = points.device
    clock = _Clock(timings, dev)
    n_alpha = model.params.alpha_bins
    n_model = len(model.points)
    radius = voting_radius(model)
    if len(ref_index) == 0:
        return _empty(dev)
    if grid is None and len(ref_index) * len(points) > _DENSE_PAIRS:
        grid = VoxelHash(points, radius)
    gen = torch.Generator().manual_seed(seed)
    if grid is not None:
        # Spatially sorted reference points: each chunk's partners lie in few cells (cache-friendly).
        ref_index = ref_index[torch.argsort(grid.cell_key(points[ref_index]), stable=True)]
    cells_per_ref = n_model * 2 * n_alpha
    if chunk <= 0:
        chunk = max(1, max_accumulator // cells_per_ref)
    compiled = use_kernels(kernels, dev)
    single = compiled and points.dtype == torch.float32 and model.points.dtype == torch.float32
    out_R, out_t, out_v = [], [], []
    for start in range(0, len(ref_index), chunk):
        refs = ref_index[start:start + chunk]
        if compiled:
            # the references' frames, for the pairs and the peaks' poses
            ref_R = align_to_x_cpu(normals[refs]) if single else align_to_x(normals[refs])
            pairs = _chunk_pairs(model, points, normals, refs, grid, radius, dedupe, max_bucket, max_partners, gen,
                                 compiled=True, ref_R=ref_R)
            clock.lap("vote")
            if pairs is None:
                continue
            # votes and peaks in one kernel, their poses in another (float32): their time counts here
            if single:
                R, t, v = vote_poses_cpu(*pairs, model.entry_code, len(refs), n_model, n_alpha, peaks_per_ref,
                                         points[refs], ref_R, model.ref_R, model.points)
            else:
                peaks = vote_peaks_cpu(*pairs, model.entry_code, len(refs), n_model, n_alpha, peaks_per_ref)
                R, t, v = _poses(model, points[refs], normals[refs], *peaks, ref_R=ref_R)
            clock.lap("peaks")
        else:
            got = _chunk_votes(model, points, normals, refs, grid, radius, dedupe, max_bucket, max_partners, gen,
                               max_votes_per_chunk)
            clock.lap("vote")
            if got is None:
                continue
            acc, active = got
            R, t, v = _peaks(model, acc, points[refs[active]], normals[refs[active]], peaks_per_ref)
            clock.lap("peaks")
        out_R.append(R)
        out_t.append(t)
        out_v.append(v)
    if not out_R:
        return _empty(dev)
    return torch.cat(out_R), torch.cat(out_t), torch.cat(out_v)


def vote_accumulator(model: PPFModel, points: torch.Tensor, normals: torch.Tensor, ref_index: torch.Tensor, *,
                     dedupe: bool = True, max_bucket: int = 0, grid: VoxelHash | None = None) -> torch.Tensor:
    """The folded vote counts (R, n_model, n_alpha) int32 of each reference point, in ``ref_index`` order.

    Bin [r, m, b] counts the model pairs of reference point m whose alpha differs from
    the scene pair's by b bins (mod n_alpha): what :func:`vote` reads its peaks from
    (with every partner, no sampling). For tests and inspection; memory R * n_model * n_alpha.
    """
    n_alpha = model.params.alpha_bins
    out = torch.zeros(len(ref_index), len(model.points), n_alpha, dtype=torch.int32, device=points.device)
    got = _chunk_votes(model, points, normals, ref_index, grid, voting_radius(model), dedupe, max_bucket, 0,
                       torch.Generator().manual_seed(0), 8_000_000)
    if got is not None:
        acc, active = got
        out[active] = acc[..., :n_alpha] + acc[..., n_alpha:]
    return out


def _empty(dev):
    empty = torch.zeros(0, device=dev)
    return empty.view(0, 3, 3), empty.view(0, 3), empty


def radius_pairs(points: torch.Tensor, refs: torch.Tensor, radius: float, grid: VoxelHash | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Every (reference, point) pair closer than ``radius``: (P,) positions in ``refs`` and (P,) point indices.

    Through ``grid`` (a :class:`VoxelHash` of ``points``), or, without one, from
    the dense (R, S) distances: fewer operations for small problems (one mask's
    points), the same pairs (the same arithmetic).
    """
    if grid is not None:
        return grid.pairs(points[refs], radius)
    d = points[None] - points[refs][:, None]
    return torch.nonzero(dot3(d, d) < radius * radius, as_tuple=True)  # as pair_geometry's |d|^2


def _partner_share(r_ok: torch.Tensor, n_refs: int, max_partners: int) -> torch.Tensor:
    """(n_refs,) the share of each reference's informative pairs (references ``r_ok``) its partner sample keeps."""
    n_ok = torch.bincount(r_ok, minlength=n_refs).clamp_min(1)
    return (max_partners / n_ok.float()).clamp(max=1.0)


def _compiled_pairs(model, points, normals, refs, radius, dedupe, max_bucket, max_partners, gen, ref_R=None):
    """:func:`_chunk_pairs` by two compiled passes: the pairs and their geometry (``_numba.scene_pairs``),
    then, after the seeded partner sample (``_numba.partner_pick``), their keys, alpha bins and buckets
    (``_numba.pair_keys``). The
    same float32 arithmetic, the same sample, the same result. ``ref_R``: ``align_to_x`` of the references'
    normals, if the caller has it."""
    from ._numba import pair_keys, partner_pick, scene_pairs

    tol = model.params.skip_planar_deg
    if ref_R is None:
        ref_R = align_to_x(normals[refs])
    r_np, pos_np, geo_np, total = scene_pairs(
        points.contiguous().numpy(), normals.contiguous().numpy(), refs.contiguous().numpy(),
        ref_R.contiguous().numpy(), np.float32(radius * radius), np.float32(math.sin(math.radians(tol))),
        np.float32(math.cos(math.radians(tol))), tol > 0)
    if len(r_np) == 0:
        return None
    if max_partners > 0:
        r_np, geo_np = partner_pick(torch.rand(int(total), generator=gen).numpy(), pos_np, r_np, geo_np, len(refs),
                                    int(max_partners))
        if len(r_np) == 0:
            return None
    got = pair_keys(r_np, geo_np, np.float32(model.dist_step), np.float32(model.angle_step),
                    int(model.n_angle), int(model.params.alpha_bins), int(model.n_keys),
                    model.offsets.to(torch.int64).contiguous().numpy(), int(max_bucket), bool(dedupe))
    if len(got[0]) == 0:
        return None
    return tuple(torch.from_numpy(x) for x in got)


def _chunk_pairs(model, points, normals, refs, grid, radius, dedupe, max_bucket, max_partners, gen,
                 compiled: bool = False, ref_R=None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """The chunk's voting scene pairs: (reference position in ``refs``, scene alpha bin, first entry of
    the feature's bucket of model pairs, bucket size), every bucket non-empty; None if no pair votes.
    ``compiled``: on the CPU, a dense search runs as two compiled passes (:func:`_compiled_pairs`, the same result)."""
    dev = points.device
    n_alpha = model.params.alpha_bins
    if compiled and grid is None and points.dtype == torch.float32:
        return _compiled_pairs(model, points, normals, refs, radius, dedupe, max_bucket, max_partners, gen, ref_R)
    r_local, j = radius_pairs(points, refs, radius, grid)
    keep = (j != refs[r_local])
    r_local, j = r_local[keep], j[keep]
    if len(j) == 0:
        return None
    ref_pts, ref_nrm = points[refs], normals[refs]
    R_s = align_to_x(ref_nrm)
    g = pair_geometry(torch.index_select(ref_pts, 0, r_local), torch.index_select(ref_nrm, 0, r_local),
                      torch.index_select(R_s, 0, r_local), torch.index_select(points, 0, j),
                      torch.index_select(normals, 0, j))
    ok = (g.dist > 0) & ~planar(g, model.params.skip_planar_deg)  # before any angle is computed
    if max_partners > 0:
        # A random sample of about max_partners informative partners per reference point.
        keep_p = _partner_share(r_local[ok], len(refs), max_partners)[r_local]
        ok &= torch.rand(len(r_local), generator=gen).to(dev) < keep_p
    idx = torch.nonzero(ok).squeeze(1)
    if len(idx) == 0:
        return None
    r_local = r_local[idx]
    f = g.take(idx).features()
    del g
    key = feature_key(f, model.dist_step, model.angle_step, model.n_angle)
    a_s = alpha_bin(f.theta, n_alpha)
    del f
    inside = key < model.n_keys  # a distance within float rounding of the table's last bin
    if not bool(inside.all()):
        r_local, key, a_s = r_local[inside], key[inside], a_s[inside]
    if dedupe:
        combo = (r_local * model.n_keys + key) * n_alpha + a_s
        uniq = torch.unique(combo)  # sorted: reference-major, as the accumulator is laid out
        a_s = uniq % n_alpha
        key = (uniq // n_alpha) % model.n_keys
        r_local = uniq // (n_alpha * model.n_keys)
    lo = model.offsets[key]
    count = model.offsets[key + 1] - lo
    nz = count > 0
    if max_bucket > 0:
        nz &= count <= max_bucket
    lo, count, r_local, a_s = lo[nz], count[nz], r_local[nz], a_s[nz]
    if len(count) == 0:
        return None
    return r_local, a_s, lo, count


def _chunk_votes(model, points, normals, refs, grid, radius, dedupe, max_bucket, max_partners, gen,
                 max_votes) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The int32 accumulator (c, n_model, 2 * n_alpha) of the chunk's voting references, and which they are."""
    got = _chunk_pairs(model, points, normals, refs, grid, radius, dedupe, max_bucket, max_partners, gen)
    if got is None:
        return None
    r_local, a_s, lo, count = got
    dev = points.device
    n_alpha = model.params.alpha_bins
    n_model = len(model.points)
    # Only reference points with at least one vote get an accumulator (on tables and
    # walls most have none once coplanar pairs are skipped).
    active, r_local = torch.unique(r_local, return_inverse=True)
    c = len(active)
    # Accumulator over (ref, m_r, a_s - a_m + n_alpha): one add per vote, no modulo;
    # the two halves of the doubled alpha axis are folded when the peaks are read.
    pair_base = r_local * (n_model * 2 * n_alpha) + a_s
    if c * n_model * 2 * n_alpha >= 2**31:
        raise ValueError(f"PPF voting: an accumulator of {c} x {n_model} x {2 * n_alpha} cells is too large; "
                         "vote in smaller chunks")
    acc = torch.zeros(c * n_model * 2 * n_alpha, dtype=torch.int32, device=dev)
    csum = torch.cumsum(count, 0)
    total = int(csum[-1])
    bounds = [0]
    for cut in range(max_votes, total, max_votes):
        bounds.append(int(torch.searchsorted(csum, torch.tensor(cut, device=dev))))
    bounds.append(len(count))
    # int32 indices: half the memory traffic of int64, and index_select / index_add_ take them.
    pair_base = pair_base.to(torch.int32)
    lo32, count32 = lo.to(torch.int32), count.to(torch.int32)
    one = torch.ones(1, dtype=torch.int32, device=dev)
    for a, b in zip(bounds[:-1], bounds[1:]):  # bounded expansion size
        if b <= a:
            continue
        n = int(csum[b - 1] - (csum[a - 1] if a > 0 else 0))
        flat = torch.repeat_interleave(pair_base[a:b], count32[a:b], output_size=n)
        flat += torch.index_select(model.entry_code, 0, _range_indices(lo32[a:b], count32[a:b], n))
        acc.index_add_(0, flat, one.expand(n))
    return acc.view(c, n_model, 2 * n_alpha), active


def _range_indices(start: torch.Tensor, count: torch.Tensor, total: int) -> torch.Tensor:
    """The concatenated ranges [start_i, start_i + count_i) (every count > 0), ``total`` = sum(count).

    int32 in, int32 out: one cumulative sum over per-element increments (1 inside a
    range, a jump at each range's first element).
    """
    first = (torch.cumsum(count, 0, dtype=torch.int64) - count)[1:]
    inc = torch.ones(total, dtype=start.dtype, device=count.device)
    inc[first] = start[1:] - (start[:-1] + count[:-1] - 1)
    inc[0] = start[0]
    return torch.cumsum(inc, 0, dtype=start.dtype)


def _peaks(model: PPFModel, acc: torch.Tensor, ref_pts: torch.Tensor, ref_nrm: torch.Tensor, peaks_per_ref: int):
    """The best local maxima of each reference's accumulator (c, n_model, 2 * n_alpha), as poses."""
    n_alpha = model.params.alpha_bins
    c, n = acc.shape[:2]
    # Fold the doubled alpha axis into a buffer padded by one bin on each side (circular),
    # then neighbouring alpha bins share a peak (quantisation error): 3-bin window sums.
    pad = torch.empty(c, n, n_alpha + 2, dtype=acc.dtype, device=acc.device)
    torch.add(acc[..., :n_alpha], acc[..., n_alpha:], out=pad[..., 1:-1])
    pad[..., 0] = pad[..., n_alpha]
    pad[..., -1] = pad[..., 1]
    smooth = pad[..., :-2] + pad[..., 1:-1]
    smooth += pad[..., 2:]
    del pad
    flat = smooth.view(c, -1)
    # Candidates first (a few times more than needed), then keep those that are local maxima
    # along alpha: far cheaper than testing every cell, and the best cell always is one.
    k = min(flat.shape[1], 4 * peaks_per_ref)
    val, idx = torch.topk(flat, k, dim=1)
    m_r, a = idx // n_alpha, idx % n_alpha
    rows = torch.arange(c, device=acc.device)[:, None]
    left = smooth[rows, m_r, (a - 1) % n_alpha]
    right = smooth[rows, m_r, (a + 1) % n_alpha]
    is_max = (val >= left) & (val >= right) & (val > 0)
    # Keep the first peaks_per_ref local maxima of each row (topk is sorted).
    rank = torch.cumsum(is_max.int(), 1)
    keep = is_max & (rank <= peaks_per_ref)
    r_i, k_i = torch.nonzero(keep, as_tuple=True)
    return _poses(model, ref_pts, ref_nrm, r_i, m_r[r_i, k_i], a[r_i, k_i], val[r_i, k_i])


def _poses(model: PPFModel, ref_pts, ref_nrm, r_i, m_r, a, val, ref_R=None):
    """Poses of the peaks (reference r_i, model point m_r, alpha bin a) with their votes ``val``;
    ``ref_R``: ``align_to_x(ref_nrm)``, if the caller has it (the same rows)."""
    n_alpha = model.params.alpha_bins
    # Bin b holds a_s - a_m = b (mod n): alpha = theta_s - theta_m ~ b bin widths.
    alpha = a.to(ref_pts.dtype) * (2.0 * math.pi / n_alpha)
    R_s = align_to_x(ref_nrm[r_i]) if ref_R is None else ref_R[r_i]
    # pose = T_s^-1 R_x(alpha) T_m :  R = R_s^T R_x(alpha) R_m,  t = s_r - R m_r
    R = R_s.transpose(1, 2) @ rot_x(alpha) @ model.ref_R[m_r]
    t = ref_pts[r_i] - (R @ model.points[m_r][..., None])[..., 0]
    return R, t, val.to(ref_pts.dtype)
