"""The network trains (finite losses), detects, and exports to the same ONNX graph posekit serves."""
import numpy as np
import pytest
import torch

from posekit.training.models import ModelSpec, build_model

SMALL = dict(input_size=(128, 96), fpn_channels=32, light_heads=True, box_batch=16, rpn_post_nms_train=50,
             rpn_post_nms_test=50, score_floor=0.0, max_detections=20)


def test_record_and_levels(installed):
    from posekit.manager import get_trainable

    rec = get_trainable("maskrcnn-mobilenet")
    assert rec.distribution == "posekit-example-trainable" and rec.trainable.levels == (3, 6)
    with pytest.raises(Exception, match="P3 up to P6"):
        ModelSpec("maskrcnn-mobilenet", 2, backbone="mobilenet_v3_large", levels=(2, 3, 4), **SMALL)
    with pytest.raises(Exception, match="mobilenet_v3_large"):
        ModelSpec("maskrcnn-mobilenet", 2, backbone="resnet18", levels=(3, 4), **SMALL)


@pytest.mark.parametrize("levels", [(3, 4, 5, 6), (4, 5)])
def test_trains_and_exports(installed, levels, tmp_path):
    import onnxruntime as ort

    from posekit.training.export import InferenceGraph, export_onnx

    torch.manual_seed(0)
    spec = ModelSpec("maskrcnn-mobilenet", 2, backbone="mobilenet_v3_large", levels=levels, norm="gn", **SMALL)
    model = build_model(spec)
    feats = model.backbone(torch.zeros(1, 3, 96, 128))
    assert list(feats) == [str(lv) for lv in levels if lv <= 5] + (["p6"] if 6 in levels else [])
    masks = torch.zeros(1, 96, 128, dtype=torch.uint8)
    masks[0, 20:60, 30:90] = 1
    target = {"boxes": torch.tensor([[30.0, 20.0, 90.0, 60.0]]), "labels": torch.tensor([1]), "masks": masks}
    losses = model.train()([torch.rand(3, 96, 128)], [target])
    assert set(losses) >= {"loss_classifier", "loss_box_reg", "loss_mask", "loss_objectness"}
    assert all(torch.isfinite(v) for v in losses.values())
    model.eval()
    path = export_onnx(model, spec, tmp_path / "m.onnx")
    x = torch.rand(1, 3, 96, 128, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = [t.numpy() for t in InferenceGraph(model, spec)(x)]
    out = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"image": x.numpy()})
    assert len(out[0]) == len(ref[0])
    np.testing.assert_allclose(out[2], ref[2], atol=1e-3)
