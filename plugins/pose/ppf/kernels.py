"""Compiled CPU kernels (numba) for the PPF stages that torch runs as many small memory-bound operations.

The torch implementations in refine.py and voting.py are the reference and the
CUDA path; on the CPU, where one ICP iteration over H poses x S points is a
dozen (H, S, 3) temporaries and gathers in torch, these kernels do the same
arithmetic per point in one pass, with no temporaries, for every iteration of
every pose in one call. The tests check them against the torch code.

:func:`available` says whether numba imports (it is a dependency of posekit;
without it the torch code runs everywhere). Compiled code is cached on disk by
numba (``__pycache__`` beside this file, or numba's user cache directory), so a
process compiles each kernel once per machine, not once per run.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

__all__ = ["align_to_x_cpu", "available", "consistency_cpu", "icp_cpu", "use_kernels", "voxel_pick_cpu",
           "vote_peaks_cpu", "vote_poses_cpu", "warm_kernels"]


@lru_cache(maxsize=1)
def available() -> bool:
    """Whether the kernels can run here: numba imports, and it has somewhere to cache them (else the
    kernels' module raises on import, and torch runs instead, with a warning)."""
    try:
        from . import _numba  # noqa: F401
    except Exception as error:  # noqa: BLE001 - any failure to import means: use torch
        if not isinstance(error, ImportError):
            import warnings

            warnings.warn(f"posekit: the compiled PPF kernels are off ({error}); torch code runs instead. "
                          "Set NUMBA_CACHE_DIR to a writable folder to use them.", stacklevel=2)
        return False
    return True


def use_kernels(choice: str, device: torch.device) -> bool:
    """Whether a stage runs the compiled kernel: ``choice`` "auto" (on the CPU, when numba imports) or "torch"."""
    return choice == "auto" and device.type == "cpu" and available()


@lru_cache(maxsize=1)
def _icp_kernel():
    from ._numba import icp

    return icp


def vote_peaks_cpu(r_local: torch.Tensor, a_s: torch.Tensor, lo: torch.Tensor, count: torch.Tensor,
                   entry_code: torch.Tensor, n_refs: int, n_model: int, n_alpha: int, peaks_per_ref: int):
    """Votes and peaks of a chunk's voting pairs in one compiled pass (see :func:`.voting._chunk_pairs`).

    Returns (P,) int64 reference positions, model points, alpha bins and (P,) float32 votes.
    """
    r, m, a, v = (torch.from_numpy(x) for x in _vote_peaks(r_local, a_s, lo, count, entry_code, n_refs, n_model,
                                                            n_alpha, peaks_per_ref))
    return r, m, a, v.to(torch.float32)


def _vote_peaks(r_local, a_s, lo, count, entry_code, n_refs, n_model, n_alpha, peaks_per_ref):
    """``_numba.vote_peaks`` of the tensors: numpy reference positions, model points, alpha bins, float64 votes."""
    from ._numba import vote_peaks

    as64 = [x.to(torch.int64).contiguous().numpy() for x in (r_local, a_s, lo, count)]
    return vote_peaks(*as64, entry_code.to(torch.int32).contiguous().numpy(), int(n_refs), int(n_model), int(n_alpha),
                      int(peaks_per_ref))


def align_to_x_cpu(normals: torch.Tensor) -> torch.Tensor:
    """:func:`.geometry.align_to_x` of (N, 3) float32 CPU normals in one compiled pass (the same values)."""
    from ._numba import align_rows

    return torch.from_numpy(align_rows(normals.to(torch.float32).contiguous().numpy()))


@lru_cache(maxsize=32)
def _alpha_trig(n_alpha: int) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of each alpha bin's angle, float32, as :func:`.voting._poses` computes them in torch."""
    alpha = torch.arange(n_alpha).to(torch.float32) * (2.0 * np.pi / n_alpha)
    return torch.cos(alpha).numpy(), torch.sin(alpha).numpy()


def vote_poses_cpu(r_local: torch.Tensor, a_s: torch.Tensor, lo: torch.Tensor, count: torch.Tensor,
                   entry_code: torch.Tensor, n_refs: int, n_model: int, n_alpha: int, peaks_per_ref: int,
                   ref_pts: torch.Tensor, ref_R: torch.Tensor, model_ref_R: torch.Tensor,
                   model_points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`vote_peaks_cpu`, then the peaks' poses (:func:`.voting._poses`) in a second compiled pass.

    ref_pts, ref_R: the chunk's (n_refs, 3) reference points and (n_refs, 3, 3) frames; model_ref_R,
    model_points: the model's. Returns (P, 3, 3) R, (P, 3) t and (P,) votes, float32.
    """
    from ._numba import peak_poses

    r, m, a, v = _vote_peaks(r_local, a_s, lo, count, entry_code, n_refs, n_model, n_alpha, peaks_per_ref)
    cos_a, sin_a = _alpha_trig(int(n_alpha))
    f32 = torch.float32
    R, t, votes = peak_poses(ref_pts.to(f32).contiguous().numpy(), ref_R.to(f32).contiguous().numpy(),
                             model_ref_R.to(f32).contiguous().numpy(), model_points.to(f32).contiguous().numpy(),
                             r, m, a, cos_a, sin_a, v)
    return torch.from_numpy(R), torch.from_numpy(t), torch.from_numpy(votes)


def voxel_pick_cpu(points: torch.Tensor, normals: torch.Tensor, step: float) -> torch.Tensor:
    """:func:`.model.voxel_downsample_index` of CPU float32 points in one compiled pass (``_numba.voxel_pick``)."""
    from ._numba import voxel_pick

    return torch.from_numpy(voxel_pick(points.detach().to(torch.float32).contiguous().numpy(),
                                       normals.detach().to(torch.float32).contiguous().numpy(),
                                       np.float32(step)))


def consistency_cpu(R: torch.Tensor, t: torch.Tensor, model_points: torch.Tensor, model_normals: torch.Tensor,
                    depth: torch.Tensor, normals: torch.Tensor, normal_valid: torch.Tensor, camera, tolerance: float,
                    cos_lim: float, region: torch.Tensor | None, normals_origin: tuple[int, int]) -> torch.Tensor:
    """:func:`~.refine.consistency_scores` on the CPU in one compiled pass (float32, as the torch code)."""
    from ._numba import consistency

    f32 = np.float32
    out = np.zeros(len(R), dtype=np.float32)
    has_region = region is not None
    reg = region.contiguous().numpy() if has_region else np.zeros((1, 1), dtype=np.bool_)
    consistency(R.detach().to(torch.float32).contiguous().numpy(), t.detach().to(torch.float32).contiguous().numpy(),
                model_points.to(torch.float32).contiguous().numpy(), model_normals.to(torch.float32).contiguous().numpy(),
                depth.to(torch.float32).contiguous().numpy(), normals.to(torch.float32).contiguous().numpy(),
                normal_valid.contiguous().numpy(), reg, has_region, f32(camera.fx), f32(camera.fy), f32(camera.cx),
                f32(camera.cy), f32(tolerance), f32(cos_lim), int(normals_origin[0]), int(normals_origin[1]), out)
    return torch.from_numpy(out)


def warm_kernels() -> None:
    """Compile the kernels (or load them from numba's cache) with a tiny problem, so that no image pays for it."""
    from types import SimpleNamespace

    grid = SimpleNamespace(origin=torch.zeros(1, 3), inv_res=torch.ones(1), high=torch.ones(1, 3),
                           strides=torch.tensor([[4, 2, 1]]), cell_base=torch.zeros(1, dtype=torch.int64),
                           index=torch.zeros(2, 8, dtype=torch.int32), surface=torch.tensor([[0.0, 0, 0, 0, 0, 1]]))
    q = torch.zeros(1, 8, 3)
    icp_cpu(torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64), q, q, None, grid,
            torch.zeros(1, dtype=torch.int64), torch.ones(1), torch.ones(1, dtype=torch.float64), 0.5, 1, 1e-4)
    one = torch.zeros(1, dtype=torch.int64)
    vote_peaks_cpu(one, one, one, one + 1, torch.zeros(8, dtype=torch.int32), 1, 2, 4, 1)
    frame = align_to_x_cpu(torch.tensor([[0.0, 0.0, 1.0]]))
    vote_poses_cpu(one, one, one, one + 1, torch.zeros(8, dtype=torch.int32), 1, 2, 4, 1, torch.zeros(1, 3), frame,
                   torch.cat([frame, frame]), torch.zeros(2, 3))
    from . import _numba as nb

    f32 = np.float32
    pts = np.array([[0.0, 0.0, 500.0], [3.0, 0.0, 500.0], [0.0, 3.0, 501.0]], np.float32)
    nrm = np.array([[0.0, 0.0, -1.0], [0.0, 0.6, -0.8], [0.6, 0.0, -0.8]], np.float32)
    nb.voxel_pick(pts, nrm, f32(1.0))
    r, _, geo, _ = nb.scene_pairs(pts, nrm, np.zeros(1, np.int64), np.eye(3, dtype=np.float32)[None], f32(100.0),
                                  f32(0.2), f32(0.98), True)
    nb.pair_keys(np.ascontiguousarray(r), np.ascontiguousarray(geo), f32(1.0), f32(0.2), 16, 4, 8 * 16**3,
                 np.zeros(8 * 16**3 + 1, np.int64), 0, True)
    nb.partner_pick(np.zeros(4, np.float32), np.zeros(len(r), np.int64), r, geo, 1, 60)
    cloud = nb.organised(np.full((8, 8), 500.0, np.float32), 0, 0, f32(500.0), f32(500.0), f32(4.0), f32(4.0), 2, 2,
                         f32(0.03))
    inside = np.ones((8, 8), np.bool_)
    nb.region_points(cloud[0], cloud[1], cloud[2], inside, inside)
    nb.cluster_full(np.eye(3)[None], np.zeros((1, 3)), np.ones(1), np.eye(4)[None], 0.9, 1.0, 1)
    nb.near_any(pts, pts[:1], f32(10.0))
    nb.near_pick(pts, nrm, pts[:1], f32(10.0), f32(1.0))
    nb.near_sample(pts, nrm, pts[:2], f32(10.0), np.zeros((2, 3), np.float32), 2)
    win, st = np.array([[0, 0, 2, 2]], np.int64), np.ones(1, np.int64)
    rays = nb.window_rays(win, st, np.eye(3, dtype=np.float32)[None], pts[:1], f32(500.0), f32(500.0), f32(1.0), f32(1.0))
    depth, mask = np.ones((2, 2), np.float32), np.ones((2, 2), np.bool_)
    nb.mask_scores(rays[:, 2].copy(), win, st, depth, mask, f32(1.0))
    depth.flags.writeable = mask.flags.writeable = False  # as a Frame and a Detection hold them
    nb.mask_scores(rays[:, 2].copy(), win, st, depth, mask, f32(1.0))
    f64 = np.float64
    verts, faces = pts.copy(), np.array([[0, 1, 2]], np.int32)
    verts.flags.writeable = faces.flags.writeable = False  # as a Mesh holds them
    hull = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    for _ in range(2):  # a hull of its own, and a small mesh's read-only vertices
        nb.hull_windows(hull, np.eye(3)[None], np.array([[0.0, 0.0, 500.0]]), f64(500.0), f64(500.0), f64(1.0),
                        f64(1.0), 8, 8)
        hull.flags.writeable = False
    for cull in (False, True):
        nb.raster_windows(verts, faces, cull, np.eye(3)[None],
                          np.array([[0.0, 0.0, 500.0]]), win, st, f64(500.0), f64(500.0), f64(1.0), f64(1.0))
    out = np.zeros(1, np.float32)
    nb.consistency(np.eye(3, dtype=np.float32)[None], pts[:1], pts, nrm, np.full((8, 8), 500.0, np.float32),
                   np.zeros((8, 8, 3), np.float32), np.zeros((8, 8), np.bool_), np.zeros((1, 1), np.bool_), False,
                   f32(500.0), f32(500.0), f32(4.0), f32(4.0), f32(1.0), f32(0.8), 0, 0, out)


def grid_arrays(grids) -> tuple[np.ndarray, ...]:
    """A :class:`~.neighbours.GridStack`'s arrays as the ICP kernel reads them, made once per stack.

    origin, inv_res, high (float32), strides, cell_base (int64), the cells' sample numbers (int32: half
    the memory of the stack's int64 index, and the kernel's random reads of it are most of its cache
    misses) and the samples with their normals (float32).
    """
    cached = getattr(grids, "_kernel_arrays", None)
    if cached is None:
        if len(grids.surface) >= 2**31:
            raise ValueError(f"ICP grids: {len(grids.surface)} samples do not fit the kernel's int32 index")
        f32, i64 = torch.float32, torch.int64
        cached = tuple(x.to(dtype).contiguous().numpy() for x, dtype in (
            (grids.origin, f32), (grids.inv_res, f32), (grids.high, f32), (grids.strides, i64), (grids.cell_base, i64),
            (grids.index, torch.int32), (grids.surface, f32)))
        grids._kernel_arrays = cached
    return cached


def icp_cpu(R: torch.Tensor, t: torch.Tensor, q: torch.Tensor, qn: torch.Tensor, use: torch.Tensor | None,
            grids, which: torch.Tensor, reach2: torch.Tensor, n_use: torch.Tensor, cos_lim: float,
            iterations: int, tolerance: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`~.refine.icp_batch`'s loop on the CPU in one compiled call (same arguments, prepared by it).

    q, qn: (1 or H, S, 3) float32; use: (H, S) bool or None; reach2: (H,) squared correspondence
    distance; n_use: (H,) usable points per pose. Returns refined R, t (float64) and the matched fraction.
    """
    H = len(R)
    Rn = R.detach().to(torch.float64).contiguous().numpy().copy()
    tn = t.detach().to(torch.float64).contiguous().numpy().copy()
    frac = np.zeros(H)
    use_np = (use.contiguous().numpy() if use is not None else np.zeros((1, 1), dtype=np.bool_))
    _icp_kernel()(
        Rn, tn, q.to(torch.float32).contiguous().numpy(), qn.to(torch.float32).contiguous().numpy(), use_np,
        use is not None, which.to(torch.int64).contiguous().numpy(), reach2.to(torch.float32).contiguous().numpy(),
        n_use.to(torch.float64).contiguous().numpy(), *grid_arrays(grids),
        np.float32(cos_lim), int(iterations), float(tolerance), frac,
    )
    dt = R.dtype
    return torch.from_numpy(Rn).to(dt), torch.from_numpy(tn).to(dt), torch.from_numpy(frac).to(dt)
