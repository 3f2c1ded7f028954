"""Task functions for the executor tests (a small module: spawned workers import it quickly)."""
from __future__ import annotations

import os


def start(offset):
    """Per-worker state: the offset and the worker's process id."""
    return {"offset": offset, "pid": os.getpid(), "calls": 0}


def add(state, task):
    """``task`` = (what, value, marker): add the offset, raise, or kill the worker once (marker file)."""
    what, value, marker = task
    state["calls"] += 1
    if what == "raise":
        raise ValueError(f"bad task {value}")
    if what == "die" and not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(3)
    if what == "always-die":
        os._exit(3)
    return value + state["offset"], state["pid"], state["calls"]


def threads(state, task):
    """The CPU threads this worker's libraries may use: torch's, OpenCV's, posekit's budget, and the most of any
    BLAS or OpenMP pool loaded (numpy's OpenBLAS among them)."""
    import cv2
    import numpy  # noqa: F401 - its OpenBLAS is loaded
    import threadpoolctl
    import torch

    from posekit.threads import budget

    pools = max(p["num_threads"] for p in threadpoolctl.threadpool_info())
    return torch.get_num_threads(), cv2.getNumThreads(), budget(), pools


def start_big(blob):
    """Per-worker state from a large argument (more than a spawn pipe's buffer)."""
    return {"offset": len(blob), "pid": os.getpid(), "calls": 0}
