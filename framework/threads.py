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

__all__ = ["budget"]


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
