"""Neighbour search on point sets in torch (CPU and CUDA alike): no all-pairs matrices.

* :class:`VoxelHash` buckets points on a cubic grid (cell keys sorted once) and
  lists every pair of a query and a point closer than a radius, looking only
  into the 27 cells around each query: the partner search of PPF voting.
* :class:`ClosestPointGrid` precomputes, for every cell of a grid near a model's
  surface, the model point nearest to the cell's centre: the correspondence
  search of ICP becomes one lookup per scene point.
"""
from __future__ import annotations

import math

import torch

__all__ = ["VoxelHash", "ClosestPointGrid", "GridStack", "expand_ranges"]

# The 27 offsets of a cell's neighbourhood, (27, 3).
_OFFSETS = torch.stack(torch.meshgrid(*(torch.arange(-1, 2),) * 3, indexing="ij"), -1).reshape(-1, 3)


def expand_ranges(start: torch.Tensor, count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The concatenated index ranges ``[start_i, start_i + count_i)`` and, per element, its range ``i``.

    One cumulative sum over per-element increments (1 inside a range, a jump at
    each range's first element); ranges with ``count_i = 0`` contribute nothing.

    Args:
        start, count: (K,) int64.

    Returns:
        (sum(count),) int64 indices, and (sum(count),) int64 range numbers.
    """
    keep = count > 0
    if not bool(keep.all()):
        idx = torch.nonzero(keep).squeeze(1)
        start, count = start[idx], count[idx]
    else:
        idx = None
    total = int(count.sum()) if len(count) else 0
    dev = count.device
    if total == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=dev)
        return empty, empty
    first = torch.cumsum(count, 0) - count
    inc = torch.ones(total, dtype=torch.int64, device=dev)
    inc[first[1:]] = start[1:] - (start[:-1] + count[:-1] - 1)
    inc[0] = start[0]
    owner = torch.repeat_interleave(torch.arange(len(count), device=dev), count)
    if idx is not None:
        owner = idx[owner]
    return torch.cumsum(inc, 0), owner


class VoxelHash:
    """Points on a cubic grid of cell size ``cell``, sorted by cell key, for radius queries.

    Args:
        points: (N, 3) float points (mm).
        cell: cell edge (mm); radius queries need ``radius <= cell``.
    """

    def __init__(self, points: torch.Tensor, cell: float) -> None:
        if cell <= 0:
            raise ValueError(f"VoxelHash: cell size must be positive, got {cell}")
        self.points = points
        self.cell = float(cell)
        dev = points.device
        if len(points) == 0:
            self.origin = torch.zeros(3, dtype=points.dtype, device=dev)
            self.dims = torch.ones(3, dtype=torch.int64, device=dev)
        else:
            # One empty cell of margin on every side: neighbour cells never wrap around.
            self.origin = points.min(0).values - self.cell
            self.dims = torch.floor((points.max(0).values - self.origin) / self.cell).long() + 2
        key = self._key(self._cells(points))
        self.sorted_keys, self.order = torch.sort(key)

    def _cells(self, x: torch.Tensor) -> torch.Tensor:
        return torch.floor((x - self.origin) / self.cell).long()

    def cell_key(self, x: torch.Tensor) -> torch.Tensor:
        """(...,) int64 key of the cell of each point (..., 3): nearby points get nearby keys."""
        return self._key(self._cells(x))

    def _key(self, c: torch.Tensor) -> torch.Tensor:
        return (c[..., 0] * self.dims[1] + c[..., 1]) * self.dims[2] + c[..., 2]

    def pairs(self, queries: torch.Tensor, radius: float, max_candidates: int = 8_000_000
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every (query, point) pair closer than ``radius`` (strictly).

        Args:
            queries: (Q, 3) query points (mm).
            radius: at most the cell size.
            max_candidates: candidates examined at once (bounds memory); queries go in chunks.

        Returns:
            (P,) query indices (increasing) and (P,) point indices into ``points``.
        """
        if radius > self.cell * (1 + 1e-6):
            raise ValueError(f"VoxelHash.pairs: radius {radius} exceeds the cell size {self.cell}")
        dev = queries.device
        out_q, out_p = [], []
        if len(queries) == 0 or len(self.points) == 0:
            empty = torch.zeros(0, dtype=torch.int64, device=dev)
            return empty, empty
        per_query = max(1.0, 27.0 * len(self.points) / max(1, int(self.dims.prod())))
        step = max(1, int(max_candidates / (4.0 * per_query)))
        offsets = _OFFSETS.to(dev)
        r2 = radius * radius
        start = 0
        while start < len(queries):
            q = queries[start:start + step]
            cells = self._cells(q)
            inside = ((cells >= 0) & (cells < self.dims)).all(1)
            keys = self._key(cells[:, None, :] + offsets[None]).reshape(-1)  # (q * 27,)
            lo = torch.searchsorted(self.sorted_keys, keys)
            hi = torch.searchsorted(self.sorted_keys, keys, right=True)
            count = (hi - lo) * inside.repeat_interleave(27).long()
            if int(count.sum()) > 4 * max_candidates and len(q) > 1:
                step = max(1, step // 4)  # a dense region: smaller chunks
                continue
            pos, owner = expand_ranges(lo, count)
            qi = owner // 27
            pj = self.order[pos]
            d = self.points[pj] - q[qi]
            close = (d * d).sum(1) < r2
            out_q.append(qi[close] + start)
            out_p.append(pj[close])
            start += len(q)
        return torch.cat(out_q), torch.cat(out_p)


class ClosestPointGrid:
    """For every grid cell near a surface, its samples nearest to the cell's centre, one per side.

    A query then costs one lookup: the sample stored for its cell, which is the
    query's nearest sample up to the cell's half-diagonal (``resolution`` * 0.87).
    That is what point-to-plane ICP needs: a point of the local surface, whose
    plane gives the residual, found in constant time. Where a thin part puts
    both faces of the surface in one cell, the cell also stores the nearest
    sample of the other face (normal opposite to the first's): a query with a
    normal picks the face it sees.

    Args:
        points: (N, 3) float samples (mm), e.g. a model's dense samples.
        normals: (N, 3) their unit normals.
        resolution: cell edge (mm).
        reach: cells whose centre is farther than this (mm) from every sample store none (-1);
            at least ``max_dist + 0.87 * resolution`` to find every sample within ``max_dist`` of a query.
    """

    def __init__(self, points: torch.Tensor, normals: torch.Tensor, resolution: float, reach: float) -> None:
        if resolution <= 0 or reach <= 0:
            raise ValueError(f"ClosestPointGrid: resolution {resolution} and reach {reach} must be positive")
        if len(points) >= 2**31:
            raise ValueError("ClosestPointGrid: too many points")
        dev, dt = points.device, points.dtype
        self.resolution, self.reach = float(resolution), float(reach)
        margin = reach + resolution
        self.origin = points.min(0).values - margin
        self.dims = torch.floor((points.max(0).values + margin - self.origin) / self.resolution).long() + 1
        self.points, self.normals = points, normals
        n_cells = int(self.dims.prod())
        # Cell centres within reach of a sample lie within k cells of the sample's own cell.
        k = int(math.floor(reach / self.resolution + 0.5))
        rng = torch.arange(-k, k + 1, device=dev)
        stencil = torch.stack(torch.meshgrid(rng, rng, rng, indexing="ij"), -1).reshape(-1, 3)
        home = torch.floor((points - self.origin) / self.resolution).long()
        chunk = max(1, 2_000_000 // len(stencil))
        scale = float(2**20) / self.resolution
        none = torch.iinfo(torch.int64).max
        layers = []
        for layer in range(2):  # 0: the nearest sample; 1: the nearest of the other face
            # Distance (quantised, high bits) and index (low bits) in one int64: one amin gives
            # the nearest sample per cell, ties to the lowest index (deterministic).
            best = torch.full((n_cells,), none, dtype=torch.int64, device=dev)
            for s in range(0, len(points), chunk):
                cells = home[s:s + chunk, None, :] + stencil[None]  # (c, K, 3)
                centre = self.origin + (cells.to(dt) + 0.5) * self.resolution
                dist = (centre - points[s:s + chunk, None, :]).norm(dim=-1)
                key = (cells * self.strides).sum(-1)
                ok = dist <= reach
                if layer == 1:
                    first = layers[0].clamp_min(0)[key]
                    ok &= (normals[first] * normals[s:s + chunk, None, :]).sum(-1) < 0
                idx = torch.arange(s, s + len(cells), device=dev)[:, None].expand(ok.shape)[ok]
                packed = (torch.round(dist[ok].double() * scale).long() << 31) | idx
                best.scatter_reduce_(0, key[ok], packed, reduce="amin")
            index = best & (2**31 - 1)
            layers.append(torch.where(best == none, torch.full_like(index, -1), index))
        self.index = torch.stack(layers).to(torch.int32)  # (2, n_cells)

    def lookup(self, x: torch.Tensor, facing: torch.Tensor | None = None) -> torch.Tensor:
        """(...,) int64 index of the stored sample for each query (..., 3), -1 where none is stored.

        ``facing`` (..., 3): the query's normal; where the nearest sample's normal points
        away from it, the other face's sample is returned.
        """
        # Queries outside the grid clamp onto its border cells, which are empty: the margin
        # is wider than the reach.
        c = torch.floor((x - self.origin) / self.resolution).long()
        c = torch.minimum(c.clamp_min_(0), self.dims - 1)
        key = (c * self.strides).sum(-1)
        first = self.index[0][key].long()
        if facing is None:
            return first
        away = (self.normals[first.clamp_min(0)] * facing).sum(-1) < 0
        return torch.where(away, self.index[1][key].long(), first)

    @property
    def strides(self) -> torch.Tensor:
        """(3,) int64: cell (i, j, k) is entry i * strides[0] + j * strides[1] + k of :attr:`index`."""
        if getattr(self, "_strides", None) is None or self._strides.device != self.dims.device:
            d = self.dims
            self._strides = torch.stack([d[1] * d[2], d[2], torch.ones_like(d[2])])
        return self._strides

    def to(self, device: str | torch.device) -> ClosestPointGrid:
        new = object.__new__(ClosestPointGrid)
        new.resolution, new.reach = self.resolution, self.reach
        new.origin, new.dims, new.index = self.origin.to(device), self.dims.to(device), self.index.to(device)
        new.points, new.normals = self.points.to(device), self.normals.to(device)
        return new

    def state(self) -> dict[str, torch.Tensor]:
        """Tensors to save (see :meth:`from_state`)."""
        return {"origin": self.origin, "dims": self.dims, "index": self.index, "points": self.points,
                "normals": self.normals,
                "resolution": torch.tensor(self.resolution), "reach": torch.tensor(self.reach)}

    @classmethod
    def from_state(cls, d: dict[str, torch.Tensor]) -> ClosestPointGrid:
        new = object.__new__(cls)
        new.resolution, new.reach = float(d["resolution"].item()), float(d["reach"].item())
        new.origin, new.dims, new.index = d["origin"], d["dims"], d["index"]
        new.points, new.normals = d["points"], d["normals"]
        return new


class GridStack:
    """Several :class:`ClosestPointGrid` (one per model) queried together: query row h uses grid ``which[h]``.

    The grids' cells and samples are concatenated, so one lookup serves poses
    of different objects at once (the ICP of every detection of an image in
    one batch). Samples are numbered in the concatenated :attr:`surface`.

    Args:
        grids: the grids; their samples and normals come along.
        dtype: of :attr:`surface` (samples and normals, (sum M, 6)).
    """

    def __init__(self, grids, dtype: torch.dtype = torch.float64) -> None:
        grids = list(grids)
        if not grids:
            raise ValueError("GridStack: no grids")
        self.n_grids = len(grids)
        cells = torch.tensor([int(g.dims.prod()) for g in grids])
        pts = torch.tensor([len(g.points) for g in grids])
        cell_base = torch.cumsum(cells, 0) - cells
        point_base = torch.cumsum(pts, 0) - pts
        dev = grids[0].index.device
        self.origin = torch.stack([g.origin for g in grids]).to(dtype)  # (G, 3)
        self.inv_res = torch.tensor([1.0 / g.resolution for g in grids], dtype=dtype, device=dev)
        self.high = torch.stack([g.dims - 1 for g in grids]).to(dtype)  # (G, 3) last cell per axis
        self.strides = torch.stack([g.strides for g in grids]).to(dtype)  # exact: cell counts < 2^53
        self.cell_base = cell_base.to(dev)
        self.reach = torch.tensor([g.reach for g in grids], dtype=dtype, device=dev)
        index = [torch.where(g.index >= 0, g.index.long() + int(b), -1) for g, b in zip(grids, point_base.tolist())]
        self.index = torch.cat(index, 1)  # (2, sum cells) int64, global sample numbers
        self.surface = torch.cat([torch.cat([g.points, g.normals], 1) for g in grids]).to(dtype)  # (sum M, 6)

    def lookup(self, x: torch.Tensor, facing: torch.Tensor, which: torch.Tensor) -> torch.Tensor:
        """(H, S) global sample index (or -1) of queries x (H, S, 3) with normals ``facing`` (H, S, 3).

        Row h is looked up in grid ``which[h]`` (see :meth:`ClosestPointGrid.lookup`).
        """
        dt = x.dtype
        u = torch.floor((x - self.origin[which][:, None].to(dt)) * self.inv_res[which][:, None, None].to(dt))
        u = torch.minimum(u.clamp_min_(0), self.high[which][:, None].to(dt)).long()
        key = (u * self.strides[which][:, None, :].long()).sum(-1) + self.cell_base[which][:, None]
        first = self.index[0][key]
        away = (self.surface[first.clamp_min(0), 3:] * facing).sum(-1) < 0
        return torch.where(away, self.index[1][key], first)
