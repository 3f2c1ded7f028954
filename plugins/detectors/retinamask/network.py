"""RetinaMask (Fu, Shvets & Berg, 2019): RetinaNet with a mask branch (the network; its builder: :mod:`.model`).

torchvision's :class:`~torchvision.models.detection.RetinaNet` finds boxes; a
Mask R-CNN mask branch (:class:`~torchvision.ops.MultiScaleRoIAlign` on the FPN
levels P2-P5, torchvision's ``MaskRCNNHeads`` and ``MaskRCNNPredictor``) then
segments its top-scoring detections. The branch trains on positive boxes: each
ground-truth box and jittered copies of it (centre shifted and size scaled by
up to ``mask_jitter`` of the box size, so IoU with the GT stays above 0.5), with
torchvision's ``maskrcnn_loss``. Sampling around the GT rather than from the
detector's own (early in training, poor) boxes keeps the mask loss useful from
the first iteration and costs no decoding.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torchvision.models.detection import RetinaNet
from torchvision.models.detection import _utils as det_utils
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.roi_heads import maskrcnn_inference, maskrcnn_loss
from torchvision.ops import boxes as box_ops

__all__ = ["RetinaMask", "jitter_boxes"]


def jitter_boxes(boxes: Tensor, copies: int, jitter: float, image_size: tuple[int, int],
                 generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """The boxes and ``copies - 1`` jittered copies of each, clipped to the image.

    Args:
        boxes: (N, 4) x0, y0, x1, y1 in pixels.
        copies: boxes per GT box (the exact box first).
        jitter: largest centre shift and log-size change, as a fraction of the box size.
        image_size: (height, width).

    Returns:
        (N * copies, 4) boxes and (N * copies,) the index of the GT box each came from.
    """
    n = boxes.shape[0]
    idx = torch.arange(n, device=boxes.device).repeat(copies)
    if n == 0 or copies <= 1:
        return boxes[idx], idx
    base = boxes.repeat(copies - 1, 1)
    wh = (base[:, 2:] - base[:, :2]).clamp(min=1.0)
    centre = (base[:, 2:] + base[:, :2]) / 2
    rand = torch.rand(base.shape[0], 4, generator=generator, device=boxes.device) * 2 - 1
    centre = centre + rand[:, :2] * jitter * wh
    wh = wh * torch.exp(rand[:, 2:] * jitter)
    jittered = torch.cat([centre - wh / 2, centre + wh / 2], dim=1)
    jittered = box_ops.clip_boxes_to_image(jittered, image_size)
    return torch.cat([boxes, jittered]), idx


def _clip_columns(boxes: Tensor, width: int, height: int) -> Tensor:
    """(N, 4) x0, y0, x1, y1 clamped to the image, without a reshape (N may be 0, also in ONNX)."""
    return torch.stack([boxes[:, 0].clamp(0, width), boxes[:, 1].clamp(0, height),
                        boxes[:, 2].clamp(0, width), boxes[:, 3].clamp(0, height)], dim=1)


class RetinaMask(RetinaNet):
    """RetinaNet plus a mask branch on its detections.

    Args:
        backbone, num_classes, **kwargs: as :class:`torchvision.models.detection.RetinaNet`
            (num_classes counts the unused background class 0).
        mask_roi_pool: RoIAlign over the FPN feature maps (14 x 14 output).
        mask_head: conv layers on the pooled features.
        mask_predictor: per-class 28 x 28 mask logits.
        mask_copies: training boxes per GT instance (1 exact + jittered copies).
        mask_jitter: jitter amplitude (fraction of the box size).
        mask_per_image: most training boxes per image (a random subset beyond).
        anchor_maps: the FPN outputs (a dict) -> those the box head and anchors run on (default: all).
    """

    def __init__(self, backbone: nn.Module, num_classes: int, *, mask_roi_pool: nn.Module,
                 mask_head: nn.Module, mask_predictor: nn.Module, mask_copies: int = 3,
                 mask_jitter: float = 0.1, mask_per_image: int = 64, anchor_maps=None, **kwargs) -> None:
        super().__init__(backbone, num_classes, **kwargs)
        # FPN outputs -> the ones with anchors (default: all; the FPN may hold levels for the mask RoIAlign only)
        self.anchor_maps = anchor_maps or (lambda features: features)
        self.mask_roi_pool = mask_roi_pool
        self.mask_head = mask_head
        self.mask_predictor = mask_predictor
        self.mask_copies, self.mask_jitter, self.mask_per_image = mask_copies, mask_jitter, mask_per_image

    def postprocess_detections(self, head_outputs: dict[str, list[Tensor]], anchors: list[list[Tensor]],
                               image_shapes: list[tuple[int, int]]) -> list[dict[str, Tensor]]:
        """Per level the best ``topk_candidates`` (anchor, class) scores above ``score_thresh``, decoded and
        clipped; then class-wise NMS and the best ``detections_per_img``.

        torchvision's RetinaNet does the same, but clips each level's boxes through a reshape that its
        ONNX export turns into ``Reshape(0, -1)``, which fails on a level with no score above the floor
        (an empty (0, 2, 2) tensor): a weak detector, or one whose heads run in 8 bits, crashed on such
        images. Here the columns are clamped and stacked, which any count, 0 included, survives.
        """
        out = []
        for index, (height, width) in enumerate(image_shapes):
            boxes, scores, labels = [], [], []
            for regression, logits, level_anchors in zip(head_outputs["bbox_regression"],
                                                         head_outputs["cls_logits"], anchors[index]):
                n_classes = logits.shape[-1]
                flat = torch.sigmoid(logits[index]).flatten()
                candidates = torch.where(flat > self.score_thresh)[0]
                top, order = flat[candidates].topk(det_utils._topk_min(candidates, self.topk_candidates, 0))
                chosen = candidates[order]
                anchor_idx = torch.div(chosen, n_classes, rounding_mode="floor")
                decoded = self.box_coder.decode_single(regression[index][anchor_idx], level_anchors[anchor_idx])
                boxes.append(_clip_columns(decoded, width, height))
                scores.append(top)
                labels.append(chosen % n_classes)
            all_boxes, all_scores, all_labels = torch.cat(boxes), torch.cat(scores), torch.cat(labels)
            keep = box_ops.batched_nms(all_boxes, all_scores, all_labels, self.nms_thresh)[: self.detections_per_img]
            out.append({"boxes": all_boxes[keep], "scores": all_scores[keep], "labels": all_labels[keep]})
        return out

    def _features(self, images: ImageList):
        features = self.backbone(images.tensors)
        feats = list(self.anchor_maps(features).values())
        return features, feats, self.head(feats), self.anchor_generator(images, feats)

    def _mask_logits(self, features, boxes: list[Tensor], image_sizes) -> Tensor:
        x = self.mask_roi_pool(features, boxes, image_sizes)
        return self.mask_predictor(self.mask_head(x))

    def _mask_loss(self, features, targets, image_sizes) -> Tensor:
        proposals, matched = [], []
        for t, size in zip(targets, image_sizes):
            boxes, idx = jitter_boxes(t["boxes"], self.mask_copies, self.mask_jitter, size)
            if boxes.shape[0] > self.mask_per_image:
                keep = torch.randperm(boxes.shape[0], device=boxes.device)[: self.mask_per_image]
                boxes, idx = boxes[keep], idx[keep]
            proposals.append(boxes)
            matched.append(idx)
        logits = self._mask_logits(features, proposals, image_sizes)
        return maskrcnn_loss(logits, proposals, [t["masks"] for t in targets],
                             [t["labels"] for t in targets], matched)

    def infer(self, images: ImageList) -> list[dict[str, Tensor]]:
        """Detections with 28 x 28 mask probabilities, in the (transformed) input's pixels."""
        features, feats, head_outputs, anchors = self._features(images)
        per_level = [x.size(2) * x.size(3) for x in feats]
        n_anchors = head_outputs["cls_logits"].size(1) // sum(per_level)
        per_level = [hw * n_anchors for hw in per_level]
        split_outputs = {k: list(v.split(per_level, dim=1)) for k, v in head_outputs.items()}
        split_anchors = [list(a.split(per_level)) for a in anchors]
        detections = self.postprocess_detections(split_outputs, split_anchors, images.image_sizes)
        boxes = [d["boxes"] for d in detections]
        logits = self._mask_logits(features, boxes, images.image_sizes)
        probs = maskrcnn_inference(logits, [d["labels"] for d in detections])
        for det, prob in zip(detections, probs):
            det["masks"] = prob
        return detections

    def forward(self, images: list[Tensor], targets: list[dict[str, Tensor]] | None = None):
        """Training: a dict of losses (focal, box regression, mask). Eval: detections per image.

        Eval detections have boxes in the original image's pixels and masks pasted to
        its size, (N, 1, H, W) probabilities, like torchvision's Mask R-CNN.
        """
        if self.training and (targets is None or any("masks" not in t for t in targets)):
            raise ValueError("RetinaMask training needs targets with boxes, labels and masks")
        original_sizes = [(int(img.shape[-2]), int(img.shape[-1])) for img in images]
        images_t, targets_t = self.transform(images, targets)
        if self.training:
            features, _, head_outputs, anchors = self._features(images_t)
            losses = self.compute_loss(targets_t, head_outputs, anchors)
            losses["loss_mask"] = self._mask_loss(features, targets_t, images_t.image_sizes)
            return losses
        detections = self.infer(images_t)
        return self.transform.postprocess(detections, images_t.image_sizes, original_sizes)
