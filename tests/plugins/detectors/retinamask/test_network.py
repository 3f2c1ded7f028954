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


def _small(score_floor: float):
    from posekit.training.models import ModelSpec, build_model

    spec = ModelSpec("retinamask", 3, backbone="tiny", input_size=(96, 64), fpn_channels=16, light_heads=True,
                     levels=(3, 4, 5), score_floor=score_floor)
    torch.manual_seed(0)
    return build_model(spec).eval(), spec


def test_postprocess_matches_torchvision_and_survives_empty_levels():
    from torchvision.models.detection import RetinaNet

    model, _ = _small(0.05)
    gen = torch.Generator().manual_seed(1)
    sizes = (48, 64)
    anchors = [[torch.rand(n, 4, generator=gen) * 40 + torch.tensor([0.0, 0.0, 8.0, 8.0]) for n in (96, 24, 6)]]
    anchors[0] = [torch.cat([a[:, :2], a[:, :2] + a[:, 2:]], 1) for a in anchors[0]]
    outputs = {"cls_logits": [torch.randn(1, n, 3, generator=gen) - 2 for n in (96, 24, 6)],
               "bbox_regression": [torch.randn(1, n, 4, generator=gen) * 0.3 for n in (96, 24, 6)]}
    ours = model.postprocess_detections(outputs, anchors, [sizes])[0]
    theirs = RetinaNet.postprocess_detections(model, outputs, anchors, [sizes])[0]
    assert len(ours["boxes"]) > 0
    for key in ("boxes", "scores", "labels"):
        assert torch.equal(ours[key], theirs[key]), key
    # A level with no score above the floor (here the coarsest): an empty part, not an error.
    outputs["cls_logits"][2] = torch.full((1, 6, 3), -20.0)
    again = model.postprocess_detections(outputs, anchors, [sizes])[0]
    assert len(again["boxes"]) > 0 and (again["boxes"][:, 2] <= 64).all() and (again["boxes"][:, 3] <= 48).all()


def test_onnx_export_runs_when_no_score_passes_the_floor(tmp_path):
    """torchvision's clip, exported, failed on an empty level: ``Reshape(0, -1)`` of a (0, 2, 2) tensor."""
    import numpy as np
    import onnxruntime as ort

    from posekit.training.export import export_onnx

    for floor, some in ((0.999, False), (0.0, True)):
        model, spec = _small(floor)
        path = export_onnx(model, spec, tmp_path / f"m{floor}.onnx")
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        x = np.random.default_rng(0).random((1, 3, 64, 96), dtype=np.float32)
        boxes, labels, scores, masks = session.run(None, {"image": x})
        assert (len(boxes) > 0) == some and boxes.shape[1:] == (4,) and masks.shape[0] == len(boxes)
