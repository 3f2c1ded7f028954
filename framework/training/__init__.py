"""Training, export and storage of posekit's learned detectors.

``posekit.training`` holds what the ``maskrcnn`` and ``retinamask`` detector
plugins need beyond inference: the cut-and-paste training data
(:mod:`~posekit.training.cutpaste`), the model definitions
(:mod:`~posekit.training.models`), the training loop
(:mod:`~posekit.training.train`), ONNX export and the two runtimes
(:mod:`~posekit.training.export`, :mod:`~posekit.training.runtime`), and the
model store (:mod:`~posekit.training.store`).

Importing this package is light; torch loads with the modules that need it.
"""
from __future__ import annotations

from .config import TrainConfig
from .store import ModelStore, StoreEntry, load_meta, store_root

__all__ = ["TrainConfig", "ModelStore", "StoreEntry", "load_meta", "store_root", "train_detector"]


def train_detector(*args, **kwargs):
    """:func:`posekit.training.train.train_detector` (imported on first call: it needs torch)."""
    from .train import train_detector as train

    return train(*args, **kwargs)
