"""RetinaMask's builder and export head, on posekit's backbones.

The backbone body and FPN come from :func:`posekit.training.backbones.build_backbone`
(P6-P7 by strided convolutions, as RetinaNet's), the anchors and mask branch from
:mod:`posekit.training.models`, the network from :mod:`.network`.
"""
from __future__ import annotations

from torch import Tensor, nn
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.retinanet import RetinaNetHead

from posekit.training.backbones import build_backbone, group_norm, transform_args
from posekit.training.models import Architecture, ModelSpec, anchor_generator, mask_branch

from .network import RetinaMask

__all__ = ["RetinaMaskArchitecture", "ARCHITECTURE", "build_retinamask"]


def build_retinamask(spec: ModelSpec) -> RetinaMask:
    """:class:`~.network.RetinaMask` for ``spec``, randomly initialised."""
    backbone = build_backbone(spec, extra="conv")
    anchors = anchor_generator(spec)
    n_anchors = anchors.num_anchors_per_location()[0]
    # GroupNorm in the subnets (as torchvision's RetinaNet v2) whatever the backbone's norm:
    # they see whole feature maps, so batch statistics play no part.
    head = RetinaNetHead(spec.fpn_channels, n_anchors, spec.num_classes + 1, norm_layer=group_norm)
    if spec.light_heads:  # two convolutions per subnet instead of four
        head.classification_head.conv = head.classification_head.conv[:2]
        head.regression_head.conv = head.regression_head.conv[:2]
    mask_pool, mask_head, mask_predictor = mask_branch(spec)
    return RetinaMask(
        backbone,
        num_classes=spec.num_classes + 1,
        anchor_generator=anchors,
        head=head,
        mask_roi_pool=mask_pool,
        mask_head=mask_head,
        mask_predictor=mask_predictor,
        mask_per_image=spec.mask_batch,
        anchor_maps=spec.anchor_maps,
        score_thresh=spec.score_floor,
        detections_per_img=spec.max_detections,
        **transform_args(spec),
    )


class RetinaMaskArchitecture(Architecture):
    """RetinaMask: :func:`build_retinamask`; the export head is :meth:`RetinaMask.infer`."""

    pools_below_anchors = True

    def build(self, spec: ModelSpec) -> nn.Module:
        return build_retinamask(spec)

    def detect(self, model: nn.Module, images: ImageList) -> list[dict[str, Tensor]]:
        return model.infer(images)


ARCHITECTURE = RetinaMaskArchitecture()
