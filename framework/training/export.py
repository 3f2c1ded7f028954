"""The inference graph of a detector, and its export to ONNX.

Both runtimes run the same graph: a (1, C, H, W) float image in [0, 1] at the
network's input size goes in; boxes (N, 4) x0, y0, x1, y1 in input pixels,
labels (N,) int64 (class k + 1 is the k-th object id), scores (N,) in [0, 1] and
masks (N, 1, 28, 28) probabilities inside each box come out. Pasting masks to
the frame's size happens after, in numpy (:mod:`posekit.training.runtime`), so
ONNX Runtime needs no torch. The detection head is the architecture's
(:meth:`posekit.training.models.Architecture.detect`).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import Tensor, nn
from torchvision.models.detection.image_list import ImageList

from ..fileio import atomic_write
from .models import Architecture, ModelSpec, architecture

__all__ = ["InferenceGraph", "export_onnx", "OUTPUT_NAMES", "OPSET"]

OUTPUT_NAMES = ("boxes", "labels", "scores", "masks")
#: torchvision's detection ops (RoIAlign, NMS) export through the TorchScript exporter from opset 11.
OPSET = 17


class InferenceGraph(nn.Module):
    """Normalise, pad to a multiple of 32, detect: the graph ONNX Runtime and torch both run.

    Args:
        model: the network of ``spec`` (put in eval mode).
        spec: its spec; ``spec.detector`` names the architecture whose head runs.
        arch: that architecture (default: looked up from the plugin table).
    """

    def __init__(self, model: nn.Module, spec: ModelSpec, arch: Architecture | None = None) -> None:
        super().__init__()
        self.model, self.spec = model.eval(), spec
        self.arch = arch if arch is not None else architecture(spec.detector)
        mean = torch.tensor(model.transform.image_mean, dtype=torch.float32).view(1, -1, 1, 1)
        std = torch.tensor(model.transform.image_std, dtype=torch.float32).view(1, -1, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        w, h = self.spec.input_size
        x = (image - self.mean) / self.std
        pad_h, pad_w = (-h) % 32, (-w) % 32
        if pad_h or pad_w:  # as GeneralizedRCNNTransform batches during training
            x = nn.functional.pad(x, (0, pad_w, 0, pad_h))
        d = self.arch.detect(self.model, ImageList(x, [(h, w)]))[0]
        return d["boxes"], d["labels"], d["scores"], d["masks"]


def export_onnx(model: nn.Module, spec: ModelSpec, path: str | Path) -> Path:
    """Export ``model``'s inference graph to ``path`` (TorchScript exporter, opset :data:`OPSET`)."""
    graph = InferenceGraph(model, spec).eval()
    w, h = spec.input_size
    example = torch.rand(1, spec.in_channels, h, w, generator=torch.Generator().manual_seed(0))

    def write(fh) -> None:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # tracer warnings about data-dependent shapes are expected here
            torch.onnx.export(graph, (example,), fh, dynamo=False, opset_version=OPSET,
                              input_names=["image"], output_names=list(OUTPUT_NAMES),
                              dynamic_axes={name: {0: "detections"} for name in OUTPUT_NAMES})

    return atomic_write(path, write, binary=True)
