"""posekit: two-stage 6DoF pose estimation of rigid objects in RGB-D images.

Stage one, a detector plugin, finds object instances in the RGB image; stage
two, a pose estimator plugin, recovers each instance's pose from depth
(point-pair-feature voting); an optional verifier picks the symmetric
pose the texture supports. ``import posekit`` is light: torch, open3d and
onnxruntime load only when a plugin that needs them is built.
"""
from __future__ import annotations

from .errors import PluginError, PosekitError
from .hookspecs import PLUGIN_KINDS, PluginRecord, Trainable, hookimpl, hookspec
from .interfaces import Detector, Plugin, PoseEstimator, Verifier
from .manager import get_plugin, list_plugins
from .params import Param, ParamError, ParamSpec
from .types import CameraIntrinsics, Detection, Frame, Mesh, ObjectModel, Pose, PoseHypothesis

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "hookimpl",
    "hookspec",
    "PluginRecord",
    "Trainable",
    "Param",
    "ParamSpec",
    "ParamError",
    "PLUGIN_KINDS",
    "list_plugins",
    "get_plugin",
    "Plugin",
    "Detector",
    "PoseEstimator",
    "Verifier",
    "CameraIntrinsics",
    "Pose",
    "Frame",
    "Detection",
    "PoseHypothesis",
    "Mesh",
    "ObjectModel",
    "PosekitError",
    "PluginError",
]
