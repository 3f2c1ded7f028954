"""The two instance-segmentation networks, built from torchvision's parts.

* ``maskrcnn``: torchvision's :class:`~torchvision.models.detection.MaskRCNN`
  on a ResNet + FPN backbone.
* ``retinamask``: RetinaMask (Fu et al., 2019): torchvision's
  :class:`~torchvision.models.detection.RetinaNet` plus a Mask R-CNN mask branch
  (RoIAlign on the FPN levels, a small conv head) applied to its top-scoring
  detections (:mod:`posekit.training.retinamask`).

A :class:`ModelSpec` says everything needed to rebuild a network (it is stored
with the weights). Backbones: ``resnet50`` (the paper's), ``resnet18`` and
``resnet34`` (lighter, the CPU default), ``tiny`` (a 4-stage residual net of
width 24-192 for quick training on a CPU). Networks trained from scratch use
GroupNorm: the batches here hold 2-8 images, too few for BatchNorm's statistics,
and frozen BatchNorm only makes sense with pretrained statistics (used when
loading a user's COCO/ImageNet checkpoint).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchvision.models import resnet
from torchvision.models.detection import MaskRCNN, RetinaNet
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.models.detection.retinanet import RetinaNetHead
from torchvision.ops import FrozenBatchNorm2d, MultiScaleRoIAlign
from torchvision.ops.feature_pyramid_network import ExtraFPNBlock

from ..errors import PluginError
from .anchors import ASPECT_RATIOS
from .config import DETECTORS

__all__ = ["ModelSpec", "build_model", "DETECTORS", "BACKBONES", "IMAGE_MEAN", "IMAGE_STD", "load_pretrained",
           "checkpoint_norm"]

#: Channels of the four residual stages of each backbone (the names are config.BACKBONES).
BACKBONES = {
    "tiny": (24, 48, 96, 192),
    "resnet18": (64, 128, 256, 512),
    "resnet34": (64, 128, 256, 512),
    "resnet50": (256, 512, 1024, 2048),
}
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ModelSpec:
    """Everything that defines a network's architecture (stored in meta.json).

    Attributes:
        detector: ``"maskrcnn"`` or ``"retinamask"``.
        num_classes: object classes (without background); class k + 1 is obj_ids[k].
        backbone: a key of :data:`BACKBONES`.
        in_channels: 3 (RGB) or 1 (gray datasets such as ITODD).
        input_size: (width, height) of the network input in pixels.
        levels: FPN levels P_l used (stride 2**l px), consecutive.
        anchor_sizes: per level, the anchor sizes in pixels.
        norm: ``"gn"`` (GroupNorm), ``"bn"`` or ``"frozen_bn"``.
        fpn_channels: FPN width (256 for ResNets; 64 for tiny).
        light_heads: smaller heads (2 convs instead of 4, a 256-wide box MLP) for CPU.
        max_detections: detections kept per image after NMS.
        score_floor: detections below this score are dropped inside the network.
        box_batch: RoIs sampled per image to train Mask R-CNN's box head (a quarter positive,
            which also train its mask head).
        mask_batch: boxes per image that train RetinaMask's mask head.
        rpn_post_nms_train, rpn_post_nms_test: proposals kept by the RPN.
    """

    detector: str
    num_classes: int
    backbone: str = "resnet18"
    in_channels: int = 3
    input_size: tuple[int, int] = (512, 384)
    levels: tuple[int, ...] = (2, 3, 4, 5, 6)
    anchor_sizes: tuple[tuple[float, ...], ...] = ()
    norm: str = "gn"
    fpn_channels: int = 256
    light_heads: bool = False
    max_detections: int = 100
    score_floor: float = 0.05
    box_batch: int = 512
    mask_batch: int = 64
    rpn_post_nms_train: int = 2000
    rpn_post_nms_test: int = 1000
    aspect_ratios: tuple[float, ...] = field(default=ASPECT_RATIOS)

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise PluginError(f"unknown detector {self.detector!r}; use one of {', '.join(DETECTORS)}")
        if self.backbone not in BACKBONES:
            raise PluginError(f"unknown backbone {self.backbone!r}; use one of {', '.join(BACKBONES)}")
        if self.in_channels not in (1, 3):
            raise PluginError(f"in_channels must be 1 or 3, got {self.in_channels}")
        if self.norm not in ("gn", "bn", "frozen_bn"):
            raise PluginError(f"norm must be gn, bn or frozen_bn, got {self.norm!r}")
        levels = tuple(int(v) for v in self.levels)
        if not levels or list(levels) != list(range(levels[0], levels[-1] + 1)) or levels[0] < 2 or levels[0] > 5:
            raise PluginError(f"levels must be consecutive, starting at 2..5, got {self.levels}")
        top = 6 if self.detector == "maskrcnn" else 7
        if levels[-1] > top:
            raise PluginError(f"{self.detector} builds FPN levels up to P{top}, got {self.levels}")
        sizes = self.anchor_sizes or tuple(tuple(4.0 * 2.0**lv * 2.0 ** (k / 3) for k in range(3)) for lv in levels)
        if len(sizes) != len(levels):
            raise PluginError(f"need one anchor size tuple per level: {len(levels)} levels, {len(sizes)} tuples")
        object.__setattr__(self, "levels", levels)
        object.__setattr__(self, "anchor_sizes", tuple(tuple(float(s) for s in t) for t in sizes))
        object.__setattr__(self, "input_size", (int(self.input_size[0]), int(self.input_size[1])))
        object.__setattr__(self, "aspect_ratios", tuple(float(a) for a in self.aspect_ratios))

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for key in ("input_size", "levels", "aspect_ratios"):
            out[key] = list(out[key])
        out["anchor_sizes"] = [list(s) for s in self.anchor_sizes]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelSpec:
        known = {f.name for f in fields(cls)}
        args = {k: v for k, v in data.items() if k in known}
        for key in ("input_size", "levels", "aspect_ratios"):
            if key in args:
                args[key] = tuple(args[key])
        if "anchor_sizes" in args:
            args["anchor_sizes"] = tuple(tuple(s) for s in args["anchor_sizes"])
        return cls(**args)

    @property
    def backbone_levels(self) -> tuple[int, ...]:
        """Levels that come from residual stages (P2-P5), the ones RoIAlign pools from."""
        return tuple(lv for lv in self.levels if lv <= 5)


def _norm_layer(kind: str) -> Any:
    if kind == "gn":
        return _group_norm
    if kind == "frozen_bn":
        return FrozenBatchNorm2d
    return nn.BatchNorm2d


def _group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with groups of about 8 channels, at most 32 groups (ResNet widths: 32)."""
    groups = max(1, min(32, channels // 8))
    while channels % groups:
        groups -= 1
    return nn.GroupNorm(groups, channels)


class TinyResNet(nn.Module):
    """A small 4-stage residual network (torchvision BasicBlocks) for CPU training.

    Stages ``layer1``-``layer4`` have strides 4, 8, 16, 32 and the widths of
    :data:`BACKBONES` ``["tiny"]``; the stem is two strided 3x3 convolutions.
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...], norm_layer: Any) -> None:
        super().__init__()
        w0 = widths[0]
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, w0 // 2, 3, 2, 1, bias=False), norm_layer(w0 // 2), nn.ReLU(inplace=True),
            nn.Conv2d(w0 // 2, w0, 3, 2, 1, bias=False), norm_layer(w0), nn.ReLU(inplace=True),
        )
        prev = w0
        for i, width in enumerate(widths, start=1):
            stride = 1 if i == 1 else 2
            down = None
            if stride != 1 or prev != width:
                down = nn.Sequential(nn.Conv2d(prev, width, 1, stride, bias=False), norm_layer(width))
            blocks = [resnet.BasicBlock(prev, width, stride, down, norm_layer=norm_layer),
                      resnet.BasicBlock(width, width, norm_layer=norm_layer)]
            setattr(self, f"layer{i}", nn.Sequential(*blocks))
            prev = width
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer4(self.layer3(self.layer2(self.layer1(self.stem(x)))))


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


def _body(spec: ModelSpec) -> nn.Module:
    norm = _norm_layer(spec.norm)
    if spec.backbone == "tiny":
        return TinyResNet(spec.in_channels, BACKBONES["tiny"], norm)
    net = getattr(resnet, spec.backbone)(weights=None, norm_layer=norm)
    if spec.in_channels != 3:
        net.conv1 = nn.Conv2d(spec.in_channels, 64, 7, 2, 3, bias=False)
        nn.init.kaiming_normal_(net.conv1.weight, mode="fan_out", nonlinearity="relu")
    return net


def build_backbone(spec: ModelSpec) -> BackboneWithFPN:
    """Residual body plus an FPN with exactly the levels of ``spec``.

    Stages above the highest needed one are not run (IntermediateLayerGetter stops there).
    """
    body = _body(spec)
    widths = BACKBONES[spec.backbone]
    stages = spec.backbone_levels
    return_layers = {f"layer{lv - 1}": str(lv) for lv in stages}
    n_extra = len(spec.levels) - len(stages)
    mode = "pool" if spec.detector == "maskrcnn" else "conv"
    extra = ExtraLevels(n_extra, spec.fpn_channels, mode)
    fpn_norm = _group_norm if spec.norm == "gn" else None
    return BackboneWithFPN(body, return_layers, [widths[lv - 2] for lv in stages], spec.fpn_channels,
                           extra_blocks=extra, norm_layer=fpn_norm)


def _anchor_generator(spec: ModelSpec) -> AnchorGenerator:
    return AnchorGenerator(spec.anchor_sizes, (spec.aspect_ratios,) * len(spec.levels))


def _transform_args(spec: ModelSpec) -> dict[str, Any]:
    """Resizing is done before the network: the transform keeps the input size."""
    w, h = spec.input_size
    mean = IMAGE_MEAN if spec.in_channels == 3 else (sum(IMAGE_MEAN) / 3,)
    std = IMAGE_STD if spec.in_channels == 3 else (sum(IMAGE_STD) / 3,)
    return {"min_size": min(w, h), "max_size": max(w, h), "image_mean": list(mean), "image_std": list(std)}


def _mask_branch(spec: ModelSpec) -> tuple[MultiScaleRoIAlign, nn.Module, nn.Module]:
    names = [str(lv) for lv in spec.backbone_levels]
    pool = MultiScaleRoIAlign(featmap_names=names, output_size=14, sampling_ratio=2)
    width = spec.fpn_channels
    layers = (width, width) if spec.light_heads else (width,) * 4
    # No normalisation on RoI batches: GroupNorm there exports to an ONNX Reshape that
    # fails on zero detections, and Mask R-CNN's original mask head has none either.
    head = MaskRCNNHeads(width, layers, 1, norm_layer=None)
    predictor = MaskRCNNPredictor(layers[-1], layers[-1], spec.num_classes + 1)
    return pool, head, predictor


def _build_maskrcnn(spec: ModelSpec) -> MaskRCNN:
    backbone = build_backbone(spec)
    names = [str(lv) for lv in spec.backbone_levels]
    rep = 128 if spec.light_heads else 1024
    box_pool = MultiScaleRoIAlign(featmap_names=names, output_size=7, sampling_ratio=2)
    box_head = TwoMLPHead(spec.fpn_channels * 49, rep)
    mask_pool, mask_head, mask_predictor = _mask_branch(spec)
    pre_train = max(spec.rpn_post_nms_train, 600)
    return MaskRCNN(
        backbone,
        num_classes=None,
        rpn_anchor_generator=_anchor_generator(spec),
        rpn_pre_nms_top_n_train=pre_train,
        rpn_post_nms_top_n_train=spec.rpn_post_nms_train,
        rpn_pre_nms_top_n_test=spec.rpn_post_nms_test,
        rpn_post_nms_top_n_test=spec.rpn_post_nms_test,
        box_roi_pool=box_pool,
        box_head=box_head,
        box_predictor=FastRCNNPredictor(rep, spec.num_classes + 1),
        box_score_thresh=spec.score_floor,
        box_detections_per_img=spec.max_detections,
        box_batch_size_per_image=spec.box_batch,
        mask_roi_pool=mask_pool,
        mask_head=mask_head,
        mask_predictor=mask_predictor,
        **_transform_args(spec),
    )


def _build_retinamask(spec: ModelSpec) -> RetinaNet:
    from .retinamask import RetinaMask

    backbone = build_backbone(spec)
    anchors = _anchor_generator(spec)
    n_anchors = anchors.num_anchors_per_location()[0]
    # GroupNorm in the subnets (as torchvision's RetinaNet v2) whatever the backbone's norm:
    # they see whole feature maps, so batch statistics play no part.
    head = RetinaNetHead(spec.fpn_channels, n_anchors, spec.num_classes + 1, norm_layer=_group_norm)
    if spec.light_heads:  # two convolutions per subnet instead of four
        head.classification_head.conv = head.classification_head.conv[:2]
        head.regression_head.conv = head.regression_head.conv[:2]
    mask_pool, mask_head, mask_predictor = _mask_branch(spec)
    return RetinaMask(
        backbone,
        num_classes=spec.num_classes + 1,
        anchor_generator=anchors,
        head=head,
        mask_roi_pool=mask_pool,
        mask_head=mask_head,
        mask_predictor=mask_predictor,
        mask_per_image=spec.mask_batch,
        score_thresh=spec.score_floor,
        detections_per_img=spec.max_detections,
        **_transform_args(spec),
    )


def build_model(spec: ModelSpec) -> nn.Module:
    """The network of ``spec``, randomly initialised (no download, ever)."""
    return _build_maskrcnn(spec) if spec.detector == "maskrcnn" else _build_retinamask(spec)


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
