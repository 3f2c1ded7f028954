"""What every trainable detector shares: training data, the training loop, export, runtimes, the model store.

An architecture (Mask R-CNN, RetinaMask, a third party's) lives in its detector
plugin's package and is known here only through the
:class:`~posekit.hookspecs.Trainable` capability on its record
(:func:`posekit.manager.list_trainable`): :mod:`~posekit.training.models` builds
it from a :class:`~posekit.training.models.ModelSpec`. Shared here: the
cut-and-paste training data (:mod:`~posekit.training.cutpaste`,
:mod:`~posekit.training.data`, :mod:`~posekit.training.augment`), the backbones
(:mod:`~posekit.training.backbones`), FPN levels and anchors
(:mod:`~posekit.training.anchors`), the settings (:mod:`~posekit.training.config`),
the training loop (:mod:`~posekit.training.train`), ONNX export and the two
runtimes (:mod:`~posekit.training.export`, :mod:`~posekit.training.runtime`),
and the model store (:mod:`~posekit.training.store`).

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
