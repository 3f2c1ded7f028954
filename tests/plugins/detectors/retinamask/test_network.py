"""RetinaMask's network: the mask branch's training boxes."""
from __future__ import annotations

import torch

from posekit.plugins.detectors.retinamask.network import jitter_boxes


def test_jittered_mask_boxes_stay_positive():
    from torchvision.ops import box_iou

    gt = torch.tensor([[10.0, 10.0, 50.0, 40.0], [0.0, 0.0, 20.0, 62.0]])
    boxes, idx = jitter_boxes(gt, 5, 0.1, (64, 96), torch.Generator().manual_seed(0))
    assert boxes.shape == (10, 4) and idx.tolist() == [0, 1] * 5
    assert torch.equal(boxes[:2], gt)
    iou = box_iou(boxes, gt)[torch.arange(10), idx]
    assert (iou > 0.5).all() and not torch.equal(boxes[2:4], gt)
    assert (boxes[:, 2] <= 96).all() and (boxes[:, 3] <= 64).all() and (boxes >= 0).all()
