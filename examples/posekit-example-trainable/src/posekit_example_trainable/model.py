"""Mask R-CNN on a MobileNetV3-Large FPN, from torchvision's parts (randomly initialised, nothing downloaded).

torchvision's ``mobilenet_v3_large`` body gives feature maps at strides 8, 16
and 32 px (its blocks 6, 12 and 16: 40, 112 and 960 channels); an FPN over the
levels the spec asks for (P6 max-pooled from P5), an RPN with the spec's
anchors and posekit's shared mask branch complete it. The body starts from
random weights, so every stage trains (``spec.trainable_stages`` is for
ImageNet bodies and is not used here).
"""
from __future__ import annotations

from torch import Tensor, nn
from torchvision.models import mobilenet_v3_large
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.image_list import ImageList
from torchvision.ops import MultiScaleRoIAlign

from posekit.plugins.detectors.maskrcnn.model import two_stage_detect
from posekit.training.backbones import IMAGE_MEAN, IMAGE_STD, ExtraLevels, norm_layer
from posekit.training.models import Architecture, ModelSpec, anchor_generator, mask_branch

__all__ = ["MobileNetMaskRCNNArchitecture", "ARCHITECTURE", "build_body"]

#: FPN level -> (index of the block of ``features`` that ends at its stride, its channels).
ENDPOINTS = {3: (6, 40), 4: (12, 112), 5: (16, 960)}


def build_body(spec: ModelSpec) -> nn.Sequential:
    """MobileNetV3-Large's ``features`` (random weights), with a 1-channel stem for gray datasets."""
    features = mobilenet_v3_large(weights=None, norm_layer=norm_layer(spec.norm)).features
    if spec.in_channels != 3:
        stem = features[0][0]
        features[0][0] = nn.Conv2d(spec.in_channels, stem.out_channels, stem.kernel_size, stem.stride, stem.padding,
                                   bias=False)
    return features


def build(spec: ModelSpec) -> MaskRCNN:
    """The network of ``spec``."""
    stages = spec.backbone_levels
    fpn = BackboneWithFPN(build_body(spec), {str(ENDPOINTS[lv][0]): str(lv) for lv in stages},
                          [ENDPOINTS[lv][1] for lv in stages], spec.fpn_channels,
                          extra_blocks=ExtraLevels(len(spec.levels) - len(stages), spec.fpn_channels, "pool"))
    names = [str(lv) for lv in stages]
    rep = 128 if spec.light_heads else 1024
    mask_pool, mask_head, mask_predictor = mask_branch(spec)
    w, h = spec.input_size
    mean, std = (IMAGE_MEAN, IMAGE_STD) if spec.in_channels == 3 else ((sum(IMAGE_MEAN) / 3,), (sum(IMAGE_STD) / 3,))
    return MaskRCNN(
        fpn, num_classes=None, rpn_anchor_generator=anchor_generator(spec),
        rpn_pre_nms_top_n_train=max(spec.rpn_post_nms_train, 600), rpn_post_nms_top_n_train=spec.rpn_post_nms_train,
        rpn_pre_nms_top_n_test=spec.rpn_post_nms_test, rpn_post_nms_top_n_test=spec.rpn_post_nms_test,
        box_roi_pool=MultiScaleRoIAlign(featmap_names=names, output_size=7, sampling_ratio=2),
        box_head=TwoMLPHead(spec.fpn_channels * 49, rep), box_predictor=FastRCNNPredictor(rep, spec.num_classes + 1),
        box_score_thresh=spec.score_floor, box_detections_per_img=spec.max_detections,
        box_batch_size_per_image=spec.box_batch, mask_roi_pool=mask_pool, mask_head=mask_head,
        mask_predictor=mask_predictor, min_size=min(w, h), max_size=max(w, h), image_mean=list(mean),
        image_std=list(std),
    )


class MobileNetMaskRCNNArchitecture(Architecture):
    """The builder and export head posekit calls (through the record's ``Trainable.architecture``)."""

    def build(self, spec: ModelSpec) -> nn.Module:
        return build(spec)

    def detect(self, model: nn.Module, images: ImageList) -> list[dict[str, Tensor]]:
        return two_stage_detect(model, images)


ARCHITECTURE = MobileNetMaskRCNNArchitecture()
