"""The tiny synthetic datasets' settings (160 x 120 pixels, a few images), shared by the synth and CLI tests."""
from __future__ import annotations

from posekit.synth import SplitSize

TINY = {"train_pbr": SplitSize(1, 1), "test": SplitSize(1, 2)}
TINY_SEED = 7
TINY_SIZE = (160, 120)
