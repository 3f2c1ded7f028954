"""Helpers shared by the selection tests."""
from __future__ import annotations

#: Training overrides for quick real training runs: a tiny backbone at 128 x 96, 16 images, 2 epochs.
TINY = dict(backbone="tiny", input_size=(128, 96), images=16, epochs=2, patience=5, batch_size=4, lr=0.01,
            warmup_iters=2, fpn_channels=32, light_heads=True, box_batch=32, mask_batch=8, rpn_post_nms_train=100,
            rpn_post_nms_test=100, crops_per_object=4, crops="train_pbr", max_objects=4, scene_backgrounds=3,
            distractors=3, score_floor=0.0)
