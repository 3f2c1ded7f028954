"""How many CPU threads one task may use, for the libraries that keep thread pools of their own.

torch's intra-op thread count is the budget: a worker of ``--executor processes``
sets it to 1, and the PPF searches that run side by side set it to 1 for their
duration. ONNX Runtime, open3d's ray casting and OpenCV otherwise start one
thread per core each, so that two one-thread workers on two cores would run
four or six busy threads and slow each other down.
"""
from __future__ import annotations

import os
import sys

__all__ = ["budget", "keep_freed_memory"]


def budget() -> int:
    """CPU threads for this task now: torch's thread count once torch is imported, else
    ``OMP_NUM_THREADS``, else 0 (the library's default: every core)."""
    torch = sys.modules.get("torch")
    if torch is not None:
        return max(1, int(torch.get_num_threads()))
    try:
        return max(0, int(os.environ.get("OMP_NUM_THREADS", "0")))
    except ValueError:
        return 0


_MALLOPT = {"M_TRIM_THRESHOLD": -1, "M_TOP_PAD": -2, "M_MMAP_THRESHOLD": -3}  # glibc's malloc.h
_KEEP = {"M_MMAP_THRESHOLD": 32 << 20, "M_TRIM_THRESHOLD": 1 << 30, "M_TOP_PAD": 256 << 20}


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of giving it back to the kernel.

    A CPU training step allocates and frees the same feature-map-sized buffers (several MB
    each) hundreds of times; by default glibc serves many from fresh ``mmap`` pages and
    returns them on free, so those buffers are page-faulted and zeroed again each time
    (23 steps of a light Mask R-CNN on one thread: 460k minor page faults by default,
    167k with this; system time 2.3 -> 1.1 s). With blocks
    up to 32 MB taken from the heap, and up to 1 GB of free heap kept, the pages stay mapped;
    the resident size then stays near its peak. Affects the whole process; a no-op (False)
    where the C library is not glibc.
    """
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return all(mallopt(_MALLOPT[name], value) == 1 for name, value in _KEEP.items())
