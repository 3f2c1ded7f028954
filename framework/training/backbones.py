"""Backbones of the learned detectors: one record per network, its body, input scaling and FPN.

Every detector architecture sees a backbone only through its :class:`Backbone`
record in :data:`BACKBONES`: the channels of its four stages (strides 4, 8, 16,
32 px), the builder of its body, the input normalisation its weights expect and
the pip package that ships its ImageNet weights (if any). :func:`build_backbone`
turns a body into torchvision's :class:`BackboneWithFPN` with exactly the FPN
levels a :class:`~posekit.training.models.ModelSpec` asks for.

Bodies expose their stages as children ``layer1`` .. ``layer4`` (after whatever
stem they have), so torchvision's IntermediateLayerGetter picks the endpoints
and stops after the highest stage needed.

Networks trained from scratch use GroupNorm: the batches here hold 2-8 images,
too few for BatchNorm's statistics, and frozen BatchNorm only makes sense with
pretrained statistics (a user's COCO/ImageNet checkpoint).
"""
from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn
from torchvision.models import resnet
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.ops import FrozenBatchNorm2d
from torchvision.ops.feature_pyramid_network import ExtraFPNBlock

from ..errors import PluginError

if TYPE_CHECKING:
    from .models import ModelSpec

__all__ = ["Backbone", "BACKBONES", "get_backbone", "build_backbone", "build_body", "transform_args",
           "norm_layer", "group_norm", "TinyResNet", "ExtraLevels", "load_pretrained", "checkpoint_norm",
           "IMAGE_MEAN", "IMAGE_STD"]

#: torchvision's ImageNet statistics (RGB, on images in [0, 1]).
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class Backbone:
    """What the detectors need to know about one backbone.

    Attributes:
        name: the key in :data:`BACKBONES` (``--backbone``).
        channels: output channels of stages ``layer1`` .. ``layer4``.
        build: ``build(in_channels, norm_layer) -> nn.Module``, a randomly initialised body
            whose children end with ``layer1`` .. ``layer4``.
        image_mean, image_std: per-channel input normalisation on RGB images in [0, 1]
            (what the body's weights were trained with).
        package: the pip package holding the ImageNet weights; "" when none exist.
        strides: the stages' strides in pixels (stage k: 2**(k + 1)).
    """

    name: str
    channels: tuple[int, int, int, int]
    build: Callable[[int, Any], nn.Module]
    image_mean: tuple[float, float, float] = IMAGE_MEAN
    image_std: tuple[float, float, float] = IMAGE_STD
    package: str = ""
    strides: tuple[int, int, int, int] = (4, 8, 16, 32)

    @property
    def pretrained(self) -> bool:
        """Whether ImageNet weights for this body are available as a pip package."""
        return bool(self.package)


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with groups of about 8 channels, at most 32 groups (ResNet widths: 32)."""
    groups = max(1, min(32, channels // 8))
    while channels % groups:
        groups -= 1
    return nn.GroupNorm(groups, channels)


def norm_layer(kind: str) -> Any:
    """The normalisation layer class of ``kind``: ``gn``, ``bn`` or ``frozen_bn``."""
    if kind == "gn":
        return group_norm
    if kind == "frozen_bn":
        return FrozenBatchNorm2d
    return nn.BatchNorm2d


class TinyResNet(nn.Module):
    """A small 4-stage residual network (torchvision BasicBlocks) for CPU training from scratch.

    Stages ``layer1``-``layer4`` have strides 4, 8, 16, 32 and the widths of
    ``BACKBONES["tiny"].channels``; the stem is two strided 3x3 convolutions.
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...], norm: Any) -> None:
        super().__init__()
        w0 = widths[0]
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, w0 // 2, 3, 2, 1, bias=False), norm(w0 // 2), nn.ReLU(inplace=True),
            nn.Conv2d(w0 // 2, w0, 3, 2, 1, bias=False), norm(w0), nn.ReLU(inplace=True),
        )
        prev = w0
        for i, width in enumerate(widths, start=1):
            stride = 1 if i == 1 else 2
            down = None
            if stride != 1 or prev != width:
                down = nn.Sequential(nn.Conv2d(prev, width, 1, stride, bias=False), norm(width))
            blocks = [resnet.BasicBlock(prev, width, stride, down, norm_layer=norm),
                      resnet.BasicBlock(width, width, norm_layer=norm)]
            setattr(self, f"layer{i}", nn.Sequential(*blocks))
            prev = width
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer4(self.layer3(self.layer2(self.layer1(self.stem(x)))))


_TINY_WIDTHS = (24, 48, 96, 192)


def _tiny(in_channels: int, norm: Any) -> nn.Module:
    return TinyResNet(in_channels, _TINY_WIDTHS, norm)


def _torchvision_resnet(depth: int) -> Callable[[int, Any], nn.Module]:
    def build(in_channels: int, norm: Any) -> nn.Module:
        net = getattr(resnet, f"resnet{depth}")(weights=None, norm_layer=norm)
        if in_channels != 3:
            net.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
            nn.init.kaiming_normal_(net.conv1.weight, mode="fan_out", nonlinearity="relu")
        return net

    return build


def _table(*records: Backbone) -> dict[str, Backbone]:
    return {r.name: r for r in records}


#: Every backbone, by name (the names are also config.BACKBONES, kept torch-free there).
BACKBONES: dict[str, Backbone] = _table(
    Backbone("tiny", _TINY_WIDTHS, _tiny),
    Backbone("resnet18", (64, 128, 256, 512), _torchvision_resnet(18)),
    Backbone("resnet34", (64, 128, 256, 512), _torchvision_resnet(34)),
    Backbone("resnet50", (256, 512, 1024, 2048), _torchvision_resnet(50)),
)


def get_backbone(name: str) -> Backbone:
    """The record of backbone ``name``.

    Raises:
        PluginError: unknown name.
    """
    try:
        return BACKBONES[name]
    except KeyError:
        raise PluginError(f"unknown backbone {name!r}; use one of {', '.join(BACKBONES)}") from None


def build_body(spec: ModelSpec) -> nn.Module:
    """The randomly initialised body of ``spec.backbone`` with ``spec.norm``."""
    return get_backbone(spec.backbone).build(spec.in_channels, norm_layer(spec.norm))


class ExtraLevels(ExtraFPNBlock):
    """FPN levels above P5: max-pooled (Mask R-CNN's P6) or strided 3x3 convs (RetinaNet's P6, P7)."""

    def __init__(self, count: int, channels: int, mode: str) -> None:
        super().__init__()
        self.count, self.mode = count, mode
        if mode == "conv":
            self.convs = nn.ModuleList(nn.Conv2d(channels, channels, 3, 2, 1) for _ in range(count))
            for conv in self.convs:
                nn.init.kaiming_uniform_(conv.weight, a=1)
                nn.init.zeros_(conv.bias)

    def forward(self, results: list[torch.Tensor], x: list[torch.Tensor], names: list[str]):
        last = results[-1]
        for i in range(self.count):
            if self.mode == "conv":
                last = self.convs[i](last if i == 0 else nn.functional.relu(last))
            else:
                last = nn.functional.max_pool2d(last, 1, 2, 0)
            results.append(last)
            names.append(f"p{6 + i}")
        return results, names


def build_backbone(spec: ModelSpec, extra: str | None = None) -> BackboneWithFPN:
    """Body plus an FPN with exactly the levels of ``spec``.

    Stages above the highest needed one are not run (IntermediateLayerGetter stops there).

    Args:
        spec: the network's spec (backbone, norm, levels, fpn_channels).
        extra: how levels above P5 are made: ``"pool"`` (Mask R-CNN) or ``"conv"``
            (RetinaNet); default by ``spec.detector``.
    """
    record = get_backbone(spec.backbone)
    body = build_body(spec)
    stages = spec.backbone_levels
    return_layers = {f"layer{lv - 1}": str(lv) for lv in stages}
    mode = extra or ("pool" if spec.detector == "maskrcnn" else "conv")
    extra_block = ExtraLevels(len(spec.levels) - len(stages), spec.fpn_channels, mode)
    fpn_norm = group_norm if spec.norm == "gn" else None
    return BackboneWithFPN(body, return_layers, [record.channels[lv - 2] for lv in stages], spec.fpn_channels,
                           extra_blocks=extra_block, norm_layer=fpn_norm)


def transform_args(spec: ModelSpec) -> dict[str, Any]:
    """Arguments of torchvision's GeneralizedRCNNTransform for ``spec``.

    Resizing is done before the network (the transform keeps the input size);
    the normalisation is the backbone's (averaged over colour for 1-channel input).
    """
    record = get_backbone(spec.backbone)
    w, h = spec.input_size
    mean, std = record.image_mean, record.image_std
    if spec.in_channels != 3:
        mean, std = (sum(mean) / 3,), (sum(std) / 3,)
    return {"min_size": min(w, h), "max_size": max(w, h), "image_mean": list(mean), "image_std": list(std)}


def checkpoint_norm(path: str | Path) -> str | None:
    """The normalisation a posekit weights.pt was trained with; None for other (or unreadable) files."""
    try:
        raw = torch.load(Path(path), map_location="cpu", weights_only=True)
        return str(raw["spec"]["norm"])
    except Exception:  # noqa: BLE001 - not a posekit file: the caller decides
        return None


_BODY_KEYS = ("conv1.", "bn1.", "layer1.", "layer2.", "layer3.", "layer4.")


def load_pretrained(model: nn.Module, path: str | Path) -> tuple[int, int]:
    """Initialise ``model`` from a user's checkpoint: every tensor whose name and shape match.

    Accepts a torchvision classification state dict (``resnet50-*.pth``: loaded into
    the backbone body), a torchvision detection state dict (e.g. COCO-pretrained
    ``maskrcnn_resnet50_fpn``; class-specific layers of other shapes are skipped),
    or a posekit ``weights.pt``. RGB first-layer weights are summed over colour for a
    1-channel network. Nothing is ever downloaded.

    Returns:
        (tensors loaded, tensors in the model).

    Raises:
        PluginError: the file is missing, unreadable, or shares no tensor with the model.
    """
    path = Path(path)
    if not path.is_file():
        raise PluginError(f"{path}: weights file not found")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the user's input
        raise PluginError(f"{path}: cannot read a torch state dict: {type(exc).__name__}: {exc}") from None
    state = raw.get("state_dict", raw.get("model", raw)) if isinstance(raw, dict) else None
    if not isinstance(state, dict):
        raise PluginError(f"{path}: expected a state dict (name -> tensor)")
    if any(k.startswith(_BODY_KEYS) for k in state) and not any(k.startswith("backbone.") for k in state):
        state = {f"backbone.body.{k}": v for k, v in state.items()}
    own = model.state_dict()
    take = {}
    for name, value in state.items():
        if name not in own or not isinstance(value, torch.Tensor):
            continue
        if value.shape != own[name].shape and value.ndim == 4 and own[name].shape[1] == 1 and value.shape[1] == 3:
            value = value.sum(dim=1, keepdim=True)
        if value.shape == own[name].shape:
            take[name] = value
    if not take:
        raise PluginError(f"{path}: no tensor matches this network by name and shape; is it a torchvision "
                          "ResNet, Mask R-CNN / RetinaNet state dict or a posekit weights.pt?")
    model.load_state_dict(OrderedDict(take), strict=False)
    return len(take), len(own)
