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

__all__ = ["available", "cluster_assign_cpu", "icp_cpu", "use_kernels", "vote_peaks_cpu", "warm_kernels"]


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
    from ._numba import vote_peaks

    as64 = [x.to(torch.int64).contiguous().numpy() for x in (r_local, a_s, lo, count)]
    got = vote_peaks(*as64, entry_code.to(torch.int32).contiguous().numpy(), int(n_refs), int(n_model), int(n_alpha),
                     int(peaks_per_ref))
    r, m, a, v = (torch.from_numpy(x) for x in got)
    return r, m, a, v.to(torch.float32)


def cluster_assign_cpu(q_var: torch.Tensor, t_var: torch.Tensor, cos_half: float, dist_thresh: float,
                       max_clusters: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`~.clustering.cluster_poses`'s greedy assignment in one compiled pass (see ``_numba.cluster_assign``).

    Returns (P,) int64 cluster index (-1: in none), (P,) int64 best symmetric variant, (P,) quaternion sign.
    """
    from ._numba import cluster_assign

    ids, best, sign = cluster_assign(q_var.detach().contiguous().numpy(), t_var.detach().contiguous().numpy(),
                                     float(cos_half), float(dist_thresh), int(max_clusters))
    return torch.from_numpy(ids), torch.from_numpy(best), torch.from_numpy(sign)


def warm_kernels() -> None:
    """Compile the kernels (or load them from numba's cache) with a tiny problem, so that no image pays for it."""
    from types import SimpleNamespace

    grid = SimpleNamespace(origin=torch.zeros(1, 3), inv_res=torch.ones(1), high=torch.ones(1, 3),
                           strides=torch.tensor([[4, 2, 1]]), cell_base=torch.zeros(1, dtype=torch.int64),
                           index=torch.zeros(2, 8, dtype=torch.int64), surface=torch.tensor([[0.0, 0, 0, 0, 0, 1]]))
    q = torch.zeros(1, 8, 3)
    icp_cpu(torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64), q, q, None, grid,
            torch.zeros(1, dtype=torch.int64), torch.ones(1), torch.ones(1, dtype=torch.float64), 0.5, 1, 1e-4)
    one = torch.zeros(1, dtype=torch.int64)
    vote_peaks_cpu(one, one, one, one + 1, torch.zeros(8, dtype=torch.int32), 1, 2, 4, 1)
    for dtype in (torch.float32, torch.float64):  # masked searches cluster float32 poses, others float64
        cluster_assign_cpu(torch.ones(1, 1, 4, dtype=dtype), torch.zeros(1, 1, 3, dtype=dtype), 0.9, 1.0, 1)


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
        n_use.to(torch.float64).contiguous().numpy(), grids.origin.to(torch.float32).contiguous().numpy(),
        grids.inv_res.to(torch.float32).contiguous().numpy(), grids.high.to(torch.float32).contiguous().numpy(),
        grids.strides.to(torch.int64).contiguous().numpy(), grids.cell_base.to(torch.int64).contiguous().numpy(),
        grids.index.contiguous().numpy(), grids.surface.to(torch.float32).contiguous().numpy(),
        np.float32(cos_lim), int(iterations), float(tolerance), frac,
    )
    dt = R.dtype
    return torch.from_numpy(Rn).to(dt), torch.from_numpy(tn).to(dt), torch.from_numpy(frac).to(dt)
