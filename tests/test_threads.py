"""posekit.threads.keep_freed_memory: freed buffers are reused without new page faults (in a subprocess:
the setting is for the whole process and cannot be undone)."""
from __future__ import annotations

import subprocess
import sys

import pytest

_PROBE = """
import resource, sys
import numpy as np
from posekit.threads import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else None
def faults_of_buffers():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = [np.ones(4 << 20, np.float32) for _ in range(4)]  # four of 16 MB each, touched
    del a
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
faults_of_buffers()
print(kept, min(faults_of_buffers() for _ in range(5)))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_keep_freed_memory_stops_refaulting_freed_buffers():
    def run(mode: str) -> tuple[str, int]:
        out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True)
        kept, faults = out.stdout.split()
        return kept, int(faults)

    kept, faults = run("keep")
    _, default_faults = run("default")
    assert kept == "True"
    # By default glibc hands part of the freed 64 MB back (trimming the heap), and it faults again
    # (about 2000 pages of 4 kB here); kept, none of it does.
    assert default_faults > 1000
    assert faults < 100
