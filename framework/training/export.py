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
from .roi_pool import BagRoIAlign

__all__ = ["InferenceGraph", "export_onnx", "OUTPUT_NAMES", "OPSET", "INFERENCE_ROI_SAMPLING", "roi_sampling_of"]

OUTPUT_NAMES = ("boxes", "labels", "scores", "masks")
#: torchvision's detection ops (RoIAlign, NMS) export through the TorchScript exporter from opset 11.
OPSET = 17
#: RoIAlign sample points per bin and axis in the deployed graph (training takes 2 x 2). One bilinear
#: sample at each bin's centre: ONNX Runtime's RoiAlign, the largest operator of the quick Mask R-CNN
#: (9-10 of 25-28 ms per 320x240 image, 1 thread), takes 2.4x less time, and the network 6 ms less
#: (demo seed 0's four detectors: 26.5-33.6 -> 20.5-27.7 ms). Their mask mAP@0.5, re-exported both
#: ways, moved by -0.008 to +0.011 (val and test). ``roi_sampling=2`` exports the training's own.
INFERENCE_ROI_SAMPLING = 1


class InferenceGraph(nn.Module):
    """Normalise, pad to a multiple of 32, detect: the graph ONNX Runtime and torch both run.

    Args:
        model: the network of ``spec`` (put in eval mode; its posekit RoI pools sample
            ``roi_sampling`` points per bin and axis from now on).
        spec: its spec; ``spec.detector`` names the architecture whose head runs.
        arch: that architecture (default: looked up from the plugin table).
        roi_sampling: RoIAlign's sampling ratio in the graph (:data:`INFERENCE_ROI_SAMPLING`; None:
            the network's own, the training's).
    """

    def __init__(self, model: nn.Module, spec: ModelSpec, arch: Architecture | None = None,
                 roi_sampling: int | None = INFERENCE_ROI_SAMPLING) -> None:
        super().__init__()
        if roi_sampling is not None:
            for module in model.modules():
                if isinstance(module, BagRoIAlign):  # posekit's pools only: another network is left as it is
                    module.sampling_ratio = int(roi_sampling)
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


def export_onnx(model: nn.Module, spec: ModelSpec, path: str | Path,
                roi_sampling: int | None = INFERENCE_ROI_SAMPLING) -> Path:
    """Export ``model``'s inference graph to ``path`` (TorchScript exporter, opset :data:`OPSET`)."""
    graph = InferenceGraph(model, spec, roi_sampling=roi_sampling).eval()
    w, h = spec.input_size
    example = torch.rand(1, spec.in_channels, h, w, generator=torch.Generator().manual_seed(0))

    def write(fh) -> None:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # tracer warnings about data-dependent shapes are expected here
            torch.onnx.export(graph, (example,), fh, dynamo=False, opset_version=OPSET,
                              input_names=["image"], output_names=list(OUTPUT_NAMES),
                              dynamic_axes={name: {0: "detections"} for name in OUTPUT_NAMES})

    return atomic_write(path, write, binary=True)


def roi_sampling_of(path: str | Path) -> int | None:
    """The RoIAlign sampling ratio of an exported graph (None: no RoiAlign, or its pools differ)."""
    import onnx

    graph = onnx.load(str(path), load_external_data=False).graph
    ratios = {onnx.helper.get_attribute_value(a) for n in graph.node if n.op_type == "RoiAlign"
              for a in n.attribute if a.name == "sampling_ratio"}
    return int(ratios.pop()) if len(ratios) == 1 else None
