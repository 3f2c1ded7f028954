"""The PPF model description: sampled points, quantised pair features, CSR table.

Every ordered pair (m_r, m_i) of sampled model points gets the feature
``F = (|d|, angle(n_r, d), angle(n_i, d), angle(n_r, n_i))`` with ``d = m_i - m_r``,
quantised into one integer key. The table lists, key by key (CSR: ``offsets``
into ``entry_code``), the reference point of each pair and its model-side
angle ``alpha_m`` packed in one int32: the angle about +x of the partner once
the reference point is moved to the origin and its normal onto +x. Features
are bounded (distance <= diameter, angles in [0, pi]), so the keys form a
dense range and a CSR table needs no hashing. Two closest-point grids (voting
samples and dense samples) make ICP correspondences one lookup each.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from posekit.fileio import atomic_write, cache_root
from posekit.types import Mesh, ObjectModel

from .features import alpha_bin, dense_pair_geometry, dot3, feature_key, planar
from .geometry import align_to_x
from .kernels import use_kernels, voxel_pick_cpu
from .neighbours import ClosestPointGrid

__all__ = ["PPFParams", "PPFModel", "sample_surface", "voxel_downsample", "voxel_downsample_index", "cache_dir"]

_VERSION = 10  # bump when the table layout or sampling changes (invalidates caches)

#: ICP correspondence distances of the coarse and the fine pass, times the sampling step.
ICP_COARSE, ICP_FINE = 1.5, 0.5


@dataclass(frozen=True)
class PPFParams:
    """Sampling and quantisation, relative to the object diameter where it says so.

    Attributes:
        sample_step: voxel size for model and scene sampling, times the diameter.
        dist_step: quantisation of the pair distance, times the diameter.
        angle_step_deg: quantisation of the three feature angles, degrees.
        alpha_bins: number of bins of the rotation angle about the normal.
        spread: also file each model pair under the neighbouring feature bins it
            lies close to (quarter-bin margin), against quantisation error.
        skip_planar_deg: drop near-coplanar pairs (both normals within this many
            degrees of perpendicular to the pair's direction and of each other),
            in the model and the scene alike. Such pairs only say "on a plane";
            on boxes and tables they fill huge buckets and swamp the votes. 0 = keep.
        max_points: cap on the voting model's points; a larger sampling step is
            used for objects that would exceed it (their scene is sampled alike).
    """

    sample_step: float = 0.05
    dist_step: float = 0.05
    angle_step_deg: float = 12.0
    alpha_bins: int = 30
    spread: bool = False
    skip_planar_deg: float = 0.0
    max_points: int = 0


def cache_dir() -> Path:
    """Folder of cached model descriptions (``POSEKIT_CACHE``, else ~/.cache/posekit)."""
    return cache_root() / "ppf"


def sample_surface(mesh: Mesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-uniform surface samples (N, 3) mm and their face normals (N, 3)."""
    v = mesh.vertices.astype(np.float64)
    f = mesh.faces.astype(np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    keep = area > 1e-12
    a, b, c, cross, area = a[keep], b[keep], c[keep], cross[keep], area[keep]
    normals = cross / (2.0 * area[:, None])
    rng = np.random.default_rng(seed)
    face = rng.choice(len(area), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    pts = w0[:, None] * a[face] + w1[:, None] * b[face] + w2[:, None] * c[face]
    return pts, normals[face]


def voxel_downsample(points: torch.Tensor, normals: torch.Tensor, step: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One point per voxel of size ``step`` and per side of the surface.

    In each cell the point nearest to the mean of its side is kept with its
    normal. A cell's points are split into two sides by the sign of their
    normal against one of them (the lowest-index point's): a thin part's two
    faces stay apart, a curved patch stays one point. Vectorized (unique + scatter).
    """
    idx = voxel_downsample_index(points, normals, step)
    return points[idx], normals[idx]


def voxel_downsample_index(points: torch.Tensor, normals: torch.Tensor, step: float, kernels: str = "torch"
                           ) -> torch.Tensor:
    """Indices of the points :func:`voxel_downsample` keeps, in cell order.

    ``kernels`` "auto": float32 points on the CPU go through one compiled pass
    (:func:`.kernels.voxel_pick_cpu`, the same indices), not a dozen small torch operations.
    """
    dev = points.device
    n = len(points)
    if n == 0:
        return torch.zeros(0, dtype=torch.int64, device=dev)
    if points.dtype == torch.float32 and use_kernels(kernels, dev):
        return voxel_pick_cpu(points, normals, step)
    cell = torch.floor(points / step).to(torch.int64)
    cell = cell - cell.min(0).values
    dims = cell.max(0).values + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    uniq, inv = torch.unique(key, return_inverse=True)
    arange = torch.arange(n, device=dev)
    first = torch.full((len(uniq),), n, dtype=torch.int64, device=dev).scatter_reduce_(0, inv, arange, reduce="amin")
    side = ((normals * normals[first][inv]).sum(1) < 0).to(torch.int64)
    group = inv * 2 + side
    n_group = 2 * len(uniq)
    count = torch.zeros(n_group, dtype=points.dtype, device=dev).index_add_(0, group, torch.ones_like(points[:, 0]))
    mean = torch.zeros(n_group, 3, dtype=points.dtype, device=dev).index_add_(0, group, points)
    mean = mean / count.clamp_min(1.0)[:, None]
    d = points - mean[group]
    # Squared distance, term by term: the same float32 roundings as the compiled pass (a 2-point side's two
    # points are equally far from its mean, so rounding alone picks one).
    dist = dot3(d, d)
    best = torch.full((n_group,), float("inf"), dtype=points.dtype, device=dev).scatter_reduce_(
        0, group, dist, reduce="amin")
    is_best = torch.nonzero(dist <= best[group]).squeeze(1)
    # Ties: keep the first index per group; empty groups (a cell with one side) drop out.
    pick = torch.full((n_group,), n, dtype=torch.int64, device=dev).scatter_reduce_(
        0, group[is_best], is_best, reduce="amin")
    return pick[pick < n]


@dataclass
class PPFModel:
    """A built model description (tensors on ``device``)."""

    obj_id: int
    diameter: float
    params: PPFParams
    points: torch.Tensor  # (N, 3) float32 mm: sampled at sample_step * diameter
    normals: torch.Tensor  # (N, 3)
    ref_R: torch.Tensor  # (N, 3, 3): rotation taking each normal onto +x
    offsets: torch.Tensor  # (n_keys + 1,) int64 CSR offsets
    entry_code: torch.Tensor  # (E,) int32: m_r * 2 * alpha_bins + (alpha_bins - alpha_m bin) per entry
    dense_points: torch.Tensor  # (M, 3) finer samples for ICP and verification
    dense_normals: torch.Tensor  # (M, 3)
    symmetries: torch.Tensor  # (K, 4, 4) shape symmetries, identity first
    n_dist: int
    n_angle: int
    step: float  # sampling step in mm (sample_step * diameter, larger if max_points capped it)
    coarse_grid: ClosestPointGrid | None = None  # nearest of ``points`` (ICP, coarse pass)
    fine_grid: ClosestPointGrid | None = None  # nearest of ``dense_points`` (ICP, fine pass)

    @property
    def dist_step(self) -> float:
        return self.params.dist_step * self.diameter

    @property
    def angle_step(self) -> float:
        return math.radians(self.params.angle_step_deg)

    @property
    def n_keys(self) -> int:
        return self.n_dist * self.n_angle**3

    @property
    def device(self) -> torch.device:
        return self.points.device

    @property
    def centre(self) -> torch.Tensor:
        """(3,) float64 mean of the dense samples (mm): where a pose puts the object, computed once."""
        got = self.__dict__.get("_centre")
        if got is None or got.device != self.dense_points.device:
            got = self.__dict__["_centre"] = self.dense_points.double().mean(0)
        return got

    @property
    def icp_distances(self) -> tuple[float, float]:
        """Correspondence distances (mm) of the coarse and the fine ICP pass."""
        return ICP_COARSE * self.step, ICP_FINE * self.step

    def to(self, device: str | torch.device) -> PPFModel:
        fields = {k: (v.to(device) if isinstance(v, (torch.Tensor, ClosestPointGrid)) else v)
                  for k, v in self.__dict__.items() if not k.startswith("_")}  # not the cached centre
        return PPFModel(**fields)

    # -- building ---------------------------------------------------------------
    @classmethod
    def build(cls, model: ObjectModel, params: PPFParams = PPFParams(), device: str = "cpu",
              use_cache: bool = True) -> PPFModel:
        """Build (or load from the disk cache) the description of ``model``."""
        path = cls._cache_path(model, params)
        if use_cache and path.exists():
            try:
                data = torch.load(path, map_location=device, weights_only=True)
                return cls._from_dict(model, params, data)
            except Exception:  # a stale or truncated cache file: rebuild
                path.unlink(missing_ok=True)
        data = cls._build_tensors(model, params)
        if use_cache:
            atomic_write(path, lambda fh: torch.save(data, fh), binary=True)
        return cls._from_dict(model, params, {k: v.to(device) for k, v in data.items()})

    @staticmethod
    def _cache_path(model: ObjectModel, params: PPFParams) -> Path:
        h = hashlib.sha1()
        h.update(np.ascontiguousarray(model.mesh.vertices).tobytes())
        h.update(np.ascontiguousarray(model.mesh.faces).tobytes())
        syms = model.geometric_symmetries if model.geometric_symmetries is not None else model.symmetries
        h.update(np.ascontiguousarray(syms).tobytes())
        h.update(json.dumps([asdict(params), model.diameter, _VERSION], sort_keys=True).encode())
        return cache_dir() / f"obj{model.obj_id:06d}-{h.hexdigest()[:16]}.pt"

    @classmethod
    def _from_dict(cls, model: ObjectModel, params: PPFParams, d: dict) -> PPFModel:
        n_angle = int(d["n_angle"].item())
        n_dist = int(d["n_dist"].item())
        grids = [ClosestPointGrid.from_state({k[len(name) + 1:]: v for k, v in d.items() if k.startswith(name + ".")})
                 for name in ("coarse_grid", "fine_grid")]
        return cls(model.obj_id, model.diameter, params, d["points"], d["normals"], d["ref_R"], d["offsets"],
                   d["entry_code"].to(torch.int32), d["dense_points"], d["dense_normals"], d["symmetries"], n_dist, n_angle,
                   float(d["step"].item()), *grids)

    @staticmethod
    def _build_tensors(model: ObjectModel, params: PPFParams) -> dict[str, torch.Tensor]:
        diam = model.diameter
        step = params.sample_step * diam
        mesh = model.mesh
        area = _mesh_area(mesh)
        # About 16 surface samples per dense (half-step) cell: enough for each cell's
        # nearest-to-mean point to be a good representative.
        count = int(min(200_000, max(20_000, 16 * area / (0.5 * step) ** 2)))
        pts_np, nrm_np = sample_surface(mesh, count, seed=model.obj_id)
        pts = torch.from_numpy(pts_np).float()
        nrm = torch.from_numpy(nrm_np).float()
        points, normals = voxel_downsample(pts, nrm, step)
        dense_p, dense_n = voxel_downsample(pts, nrm, 0.5 * step)
        while params.max_points and len(points) > params.max_points:
            step *= 1.05 * math.sqrt(len(points) / params.max_points)
            points, normals = voxel_downsample(pts, nrm, step)
        ref_R = align_to_x(normals)
        dist_step = params.dist_step * diam
        angle_step = math.radians(params.angle_step_deg)
        n_angle = int(math.ceil(math.pi / angle_step))
        n_dist = int(math.floor(1.05 * diam / dist_step)) + 1
        n_alpha = params.alpha_bins
        n = len(points)
        keys, codes = [], []
        rows_per_chunk = max(1, 1_000_000 // max(1, n))
        for start in range(0, n, rows_per_chunk):  # reference rows in chunks: bounded memory
            rows = torch.arange(start, min(n, start + rows_per_chunk))
            g = dense_pair_geometry(points[rows], normals[rows], ref_R[rows], points, normals)
            ok = (g.dist < n_dist * dist_step) & ~planar(g, params.skip_planar_deg)
            ok[torch.arange(len(rows)), rows] = False  # no pair of a point with itself
            r, j = torch.nonzero(ok, as_tuple=True)
            sub = g.take(r * n + j).features()  # angles only of the pairs kept
            del g
            key = feature_key(sub, dist_step, angle_step, n_angle)
            a_m = alpha_bin(sub.theta, n_alpha)
            m_r = rows[r]
            if params.spread:
                raw = torch.stack([sub.dist / dist_step, sub.a1 / angle_step, sub.a2 / angle_step,
                                   sub.a3 / angle_step], 1)
                key, m_r, a_m = _spread(key, raw, m_r, a_m, n_dist, n_angle)
            keys.append(key.to(torch.int32))
            codes.append((m_r * (2 * n_alpha) + (n_alpha - a_m)).to(torch.int32))
        key = torch.cat(keys)
        order = torch.argsort(key, stable=True)  # int32 keys: the table grouped by key
        code = torch.index_select(torch.cat(codes), 0, order)
        key = torch.index_select(key, 0, order).long()
        n_keys = n_dist * n_angle**3
        counts = torch.bincount(key, minlength=n_keys)
        offsets = torch.zeros(n_keys + 1, dtype=torch.int64)
        offsets[1:] = torch.cumsum(counts, 0)
        syms = model.geometric_symmetries if model.geometric_symmetries is not None else model.symmetries
        out = {
            "points": points, "normals": normals, "ref_R": ref_R, "offsets": offsets,
            "entry_code": code,
            "dense_points": dense_p, "dense_normals": dense_n,
            "symmetries": torch.from_numpy(np.array(syms)).float(),
            "n_dist": torch.tensor(n_dist), "n_angle": torch.tensor(n_angle), "step": torch.tensor(step),
        }
        for name, pts_g, nrm_g, dist in (("coarse_grid", points, normals, ICP_COARSE * step),
                                         ("fine_grid", dense_p, dense_n, ICP_FINE * step)):
            grid = ClosestPointGrid(pts_g, nrm_g, resolution=dist, reach=dist * (1.0 + 0.5 * math.sqrt(3.0)))
            out.update({f"{name}.{k}": v for k, v in grid.state().items()})
        return out


def _mesh_area(mesh: Mesh) -> float:
    v = mesh.vertices.astype(np.float64)
    f = mesh.faces.astype(np.int64)
    return float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


def _spread(key, raw, ii, alpha, n_dist, n_angle):
    """File pairs also under the neighbouring bin of each dimension they lie within a quarter bin of."""
    frac = raw - torch.floor(raw)
    q = torch.floor(raw).to(torch.int64)
    q[:, 1:] = q[:, 1:].clamp(0, n_angle - 1)
    offs = torch.where(frac < 0.25, -1, torch.where(frac > 0.75, 1, 0))
    out_k, out_i, out_a = [key], [ii], [alpha]
    for mask_bits in range(1, 16):
        dims = torch.tensor([(mask_bits >> d) & 1 for d in range(4)], dtype=torch.bool)
        moved = q + offs * dims.to(torch.int64)
        sel = ((offs != 0) | ~dims).all(1)
        limit = torch.tensor([n_dist - 1, n_angle - 1, n_angle - 1, n_angle - 1])
        sel &= ((moved >= 0) & (moved <= limit)).all(1)
        if not sel.any():
            continue
        m = moved[sel]
        out_k.append(((m[:, 0] * n_angle + m[:, 1]) * n_angle + m[:, 2]) * n_angle + m[:, 3])
        out_i.append(ii[sel])
        out_a.append(alpha[sel])
    return torch.cat(out_k), torch.cat(out_i), torch.cat(out_a)
