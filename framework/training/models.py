"""The two instance-segmentation networks, built from torchvision's parts.

* ``maskrcnn``: torchvision's :class:`~torchvision.models.detection.MaskRCNN`
  on a ResNet + FPN backbone.
* ``retinamask``: RetinaMask (Fu et al., 2019): torchvision's
  :class:`~torchvision.models.detection.RetinaNet` plus a Mask R-CNN mask branch
  (RoIAlign on the FPN levels, a small conv head) applied to its top-scoring
  detections (:mod:`posekit.training.retinamask`).

A :class:`ModelSpec` says everything needed to rebuild a network (it is stored
with the weights). The backbones, their input normalisation and their FPN are
in :mod:`posekit.training.backbones`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from torch import nn
from torchvision.models.detection import MaskRCNN, RetinaNet
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.models.detection.retinanet import RetinaNetHead
from torchvision.ops import MultiScaleRoIAlign

from ..errors import PluginError
from .anchors import ASPECT_RATIOS
from .backbones import (BACKBONES, IMAGE_MEAN, IMAGE_STD, ExtraLevels, TinyResNet, build_backbone,
                        checkpoint_norm, group_norm, load_pretrained, transform_args)
from .config import DETECTORS

# Backbone names re-exported for callers written before posekit.training.backbones existed.
__all__ = ["ModelSpec", "build_model", "DETECTORS", "BACKBONES", "IMAGE_MEAN", "IMAGE_STD", "load_pretrained",
           "checkpoint_norm", "build_backbone", "TinyResNet", "ExtraLevels"]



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
        trainable_stages: of the body's stem and 4 stages, how many (from the top) are trained; 5: all.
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
    trainable_stages: int = 5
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
        if not 0 <= self.trainable_stages <= 5:
            raise PluginError(f"trainable_stages must be 0 to 5 (stem + 4 stages), got {self.trainable_stages}")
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


def _anchor_generator(spec: ModelSpec) -> AnchorGenerator:
    return AnchorGenerator(spec.anchor_sizes, (spec.aspect_ratios,) * len(spec.levels))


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
        **transform_args(spec),
    )


def _build_retinamask(spec: ModelSpec) -> RetinaNet:
    from .retinamask import RetinaMask

    backbone = build_backbone(spec)
    anchors = _anchor_generator(spec)
    n_anchors = anchors.num_anchors_per_location()[0]
    # GroupNorm in the subnets (as torchvision's RetinaNet v2) whatever the backbone's norm:
    # they see whole feature maps, so batch statistics play no part.
    head = RetinaNetHead(spec.fpn_channels, n_anchors, spec.num_classes + 1, norm_layer=group_norm)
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
        **transform_args(spec),
    )


def build_model(spec: ModelSpec) -> nn.Module:
    """The network of ``spec``, randomly initialised (no download, ever)."""
    return _build_maskrcnn(spec) if spec.detector == "maskrcnn" else _build_retinamask(spec)
