"""BOP-format datasets: reader, writer, symmetries, meshes."""
from __future__ import annotations

from .bop import BopDataset, BopSplit, GtInstance, Target, load_json
from .symmetry import rotation_about_axis, symmetry_spec, symmetry_transforms

__all__ = [
    "BopDataset",
    "BopSplit",
    "GtInstance",
    "Target",
    "load_json",
    "rotation_about_axis",
    "symmetry_spec",
    "symmetry_transforms",
]
