"""Mask R-CNN (He et al., 2017) from torchvision's parts, on posekit's backbones.

The backbone body and its FPN come from :func:`posekit.training.backbones.build_backbone`
with exactly the levels of the spec (P6 by max-pooling); the RPN's anchors and the mask
branch from :mod:`posekit.training.models`. Light heads (for CPU) use a 128-wide box
MLP instead of 1024 and two mask convolutions instead of four. With ``box_head_norm="layer"``
the box MLP normalises each layer (LayerNorm) before its ReLU.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.rpn import RegionProposalNetwork

from posekit.training.backbones import build_backbone, transform_args
from posekit.training.models import Architecture, ModelSpec, anchor_generator, mask_branch
from posekit.training.roi_pool import BagRoIAlign

__all__ = ["MaskRCNNArchitecture", "ARCHITECTURE", "build_maskrcnn", "LayerNormMLPHead"]


class LayerNormMLPHead(nn.Module):
    """torchvision's two-layer box MLP (``fc6``, ``fc7``: its parameter names) with LayerNorm before each ReLU.

    Trained from scratch with AdamW, the plain MLP's first layer (fan-in 64 x 7 x 7) loses
    most of its units for good: each step moves every weight by about the learning rate, so
    a unit's pre-activation can turn negative for every RoI, and then gets no gradient. In
    the 12 quick Mask R-CNNs of three demo runs, 2 to 112 (median 51) of fc6's 128 units fired
    on 3 test images; on seed 0's ycbv-like only 2, so that its classifier scored every object about 1/7 and its
    val mask mAP@0.5 stayed at 0.17. Normalised, every RoI has units on both sides of zero.
    """

    def __init__(self, in_channels: int, representation_size: int) -> None:
        super().__init__()
        self.fc6 = nn.Linear(in_channels, representation_size)
        self.norm6 = nn.LayerNorm(representation_size)
        self.fc7 = nn.Linear(representation_size, representation_size)
        self.norm7 = nn.LayerNorm(representation_size)

    def forward(self, x: Tensor) -> Tensor:
        x = torch.relu(self.norm6(self.fc6(x.flatten(start_dim=1))))
        return torch.relu(self.norm7(self.fc7(x)))


def build_maskrcnn(spec: ModelSpec) -> MaskRCNN:
    """torchvision's :class:`~torchvision.models.detection.MaskRCNN` for ``spec``, randomly initialised."""
    backbone = build_backbone(spec, extra="pool")
    rep = spec.box_units
    box_pool = BagRoIAlign(featmap_names=list(spec.pool_features), output_size=7, sampling_ratio=2)
    head_class = LayerNormMLPHead if spec.box_head_norm == "layer" else TwoMLPHead
    box_head = head_class(spec.fpn_channels * 49, rep)
    mask_pool, mask_head, mask_predictor = mask_branch(spec)
    pre_train = max(spec.rpn_post_nms_train, 600)
    model = MaskRCNN(
        backbone,
        num_classes=None,
        rpn_anchor_generator=anchor_generator(spec),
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
    if spec.pool_only_levels:  # the FPN has levels for RoIAlign only: not for the RPN
        model.rpn.__class__ = AnchorLevelsRPN
        model.rpn.spec = spec
    return model


class AnchorLevelsRPN(RegionProposalNetwork):
    """torchvision's RPN on the FPN levels that carry anchors (``spec.anchor_maps``), same parameters.

    Set as the class of a built model's ``rpn`` (with ``spec``), so its parameter names stay torchvision's.
    """

    spec: ModelSpec

    def forward(self, images: ImageList, features: dict[str, Tensor], targets=None):
        return super().forward(images, self.spec.anchor_maps(features), targets)


def two_stage_detect(model: nn.Module, images: ImageList) -> list[dict[str, Tensor]]:
    """A torchvision two-stage model's inference after its transform: backbone, RPN, RoI heads."""
    features = model.backbone(images.tensors)
    proposals, _ = model.rpn(images, features)
    detections, _ = model.roi_heads(features, proposals, images.image_sizes)
    return detections


class MaskRCNNArchitecture(Architecture):
    """Mask R-CNN: :func:`build_maskrcnn`; the export head runs backbone, RPN and RoI heads."""

    pools_below_anchors = True

    def build(self, spec: ModelSpec) -> nn.Module:
        return build_maskrcnn(spec)

    def detect(self, model: nn.Module, images: ImageList) -> list[dict[str, Tensor]]:
        return two_stage_detect(model, images)


ARCHITECTURE = MaskRCNNArchitecture()
