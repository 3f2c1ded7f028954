"""Synthetic BOP-format datasets: procedural and YCB meshes, pybullet placement, a depth sensor model.

``posekit synth --profile NAME --out DIR`` (or :func:`generate`) writes a
dataset of one of the :data:`PROFILES`; ``posekit synth --models DIR``
(:func:`generate_from_models`) renders training data for the models of any
BOP dataset. Heavy libraries (open3d, pybullet, cv2) load when used.
"""
from __future__ import annotations

from .generator import SPLITS, SynthReport, default_camera, generate, generate_from_models
from .profiles import FULL_SIZES, PROFILES, QUICK_SIZES, Profile, SplitSize, get_profile, parse_sizes

__all__ = [
    "generate",
    "generate_from_models",
    "default_camera",
    "SynthReport",
    "SPLITS",
    "PROFILES",
    "Profile",
    "SplitSize",
    "QUICK_SIZES",
    "FULL_SIZES",
    "get_profile",
    "parse_sizes",
]
