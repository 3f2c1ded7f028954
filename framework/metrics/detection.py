"""Detection mAP at IoU 0.5 (COCO protocol), for masks and for boxes.

The COCO evaluation itself is faster-coco-eval's (a drop-in, faster
pycocotools): posekit only builds the COCO dictionaries in memory. The score
is COCO's ``stats[1]``: AP at IoU 0.5, all areas, up to 100 detections per
image, 101-point interpolated precision, averaged over the categories that
have ground truth.
"""
from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..types import Detection, bbox_from_mask

if TYPE_CHECKING:  # pragma: no cover
    from ..datasets import BopSplit

__all__ = ["DetectionScores", "detection_map", "split_detection_map", "MIN_VISIB_FRACT"]

#: GT instances less visible than this are "ignore" regions (BOP's visib_gt_min).
MIN_VISIB_FRACT = 0.1


@dataclass(frozen=True)
class DetectionScores:
    """COCO AP at IoU 0.5 of a detector on a set of images.

    Attributes:
        mask_map50: AP50 of the masks ('segm'); 0.0 when there is no GT.
        box_map50: AP50 of the boxes ('bbox'); 0.0 when there is no GT.
        n_images: images evaluated.
        n_gt: GT instances that count (ignore regions excluded).
        n_det: detections.
    """

    mask_map50: float
    box_map50: float
    n_images: int
    n_gt: int
    n_det: int


def _rle(mask: np.ndarray) -> dict[str, Any]:
    from faster_coco_eval.core import mask as mask_api

    return mask_api.encode(np.asfortranarray(np.asarray(mask, dtype=np.uint8)[:, :, None]))[0]


def _image_size(index: int, gt_i: Sequence[tuple], pred_i: Sequence[Detection]) -> tuple[int, int]:
    shapes = {tuple(np.shape(g[1])) for g in gt_i} | {tuple(d.mask.shape) for d in pred_i}
    if len(shapes) > 1:
        raise ValueError(f"image {index}: masks of different sizes {sorted(shapes)}")
    return shapes.pop() if shapes else (1, 1)


def _coco_dicts(gt, pred, class_agnostic: bool) -> tuple[dict, list[dict], int]:
    """The COCO ground-truth dict, the results list, and the number of non-ignored GT."""
    images, anns, dets, cats = [], [], [], set()
    n_gt = 0
    for i, (gt_i, pred_i) in enumerate(zip(gt, pred)):
        h, w = _image_size(i, gt_i, pred_i)
        images.append({"id": i + 1, "height": h, "width": w})
        for entry in gt_i:
            obj_id, mask = entry[0], np.asarray(entry[1], bool)
            ignore = bool(entry[2]) if len(entry) > 2 else False
            cat = 1 if class_agnostic else int(obj_id)
            cats.add(cat)
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": cat, "segmentation": _rle(mask),
                         "area": float(mask.sum()), "bbox": list(bbox_from_mask(mask)), "iscrowd": int(ignore)})
            n_gt += not ignore
        for det in pred_i:
            cat = 1 if class_agnostic else det.obj_id
            cats.add(cat)
            dets.append({"image_id": i + 1, "category_id": cat, "score": det.score,
                         "segmentation": _rle(det.mask), "bbox": list(det.bbox_xywh)})
    gt_dict = {"images": images, "annotations": anns, "categories": [{"id": c, "name": str(c)} for c in sorted(cats)]}
    return gt_dict, dets, n_gt


def _ap50(gt_dict: dict, dets: list[dict], iou_type: str) -> float:
    from faster_coco_eval import COCO, COCOeval_faster

    quiet = lambda *args, **kwargs: None  # noqa: E731 - COCO's progress chatter
    coco_gt = COCO(gt_dict, print_function=quiet)
    coco_dt = coco_gt.loadRes([dict(d) for d in dets]) if dets else coco_gt.loadRes([])
    ev = COCOeval_faster(coco_gt, coco_dt, iouType=iou_type, print_function=quiet)
    ev.evaluate()
    ev.accumulate()
    ev.summarize()
    ap = float(ev.stats[1])
    return ap if ap >= 0 and math.isfinite(ap) else 0.0


def detection_map(
    gt: Sequence[Sequence[tuple]],
    pred: Sequence[Sequence[Detection]],
    *,
    class_agnostic: bool = False,
) -> DetectionScores:
    """COCO AP at IoU 0.5 of ``pred`` against ``gt``, for masks and boxes.

    Args:
        gt: per image, ``(obj_id, visible mask (H, W) bool)`` per GT instance; a
            third element ``True`` marks an ignore region (COCO ``iscrowd``:
            detections on it are neither true nor false positives).
        pred: per image (same order), its detections.
        class_agnostic: score localisation only (every object id counts as one class).

    Returns:
        The scores. Without any (non-ignored) GT both APs are 0.0 (AP is undefined
        there; 0.0 so that a selector never prefers it). Detections in images
        without GT are false positives of their class; a class with detections
        but no GT anywhere does not enter the mean (COCO).
    """
    if len(gt) != len(pred):
        raise ValueError(f"gt has {len(gt)} images but pred has {len(pred)}")
    gt_dict, dets, n_gt = _coco_dicts(gt, pred, class_agnostic)
    if n_gt == 0:
        return DetectionScores(0.0, 0.0, len(gt), 0, len(dets))
    # COCO rewrites the dicts it is given (rle, ignore flags): give each run its own copy.
    segm = _ap50({**gt_dict, "annotations": [dict(a) for a in gt_dict["annotations"]]}, dets, "segm")
    box = _ap50({**gt_dict, "annotations": [dict(a) for a in gt_dict["annotations"]]}, dets, "bbox")
    return DetectionScores(segm, box, len(gt), n_gt, len(dets))


def split_gt_masks(split: BopSplit, scene_id: int, im_id: int) -> list[tuple[int, np.ndarray, bool]]:
    """GT of one image for :func:`detection_map`: (obj_id, mask_visib, ignore).

    Instances with ``0 <= visib_fract < 0.1`` or an empty visible mask are ignore regions.
    """
    out = []
    for inst in split.gt(scene_id, im_id):
        mask = split.mask(scene_id, im_id, inst.gt_index, visible=True)
        ignore = (0.0 <= inst.visib_fract < MIN_VISIB_FRACT) or not mask.any()
        out.append((inst.obj_id, mask, ignore))
    return out


def split_detection_map(
    split: BopSplit,
    pred: Mapping[tuple[int, int], Sequence[Detection]],
    *,
    class_agnostic: bool = False,
    progress: bool = False,
    obj_ids: Collection[int] | None = None,
) -> DetectionScores:
    """:func:`detection_map` of detections on the images of a split (GT from mask_visib).

    Args:
        split: the split whose GT to score against.
        pred: detections per image (scene_id, im_id); exactly the images in ``pred``
            are scored (give an empty list for an image with no detections).
        class_agnostic: see :func:`detection_map`.
        progress: show a progress bar while loading GT masks.
        obj_ids: score only these objects' GT (those a detector was trained for); None: every object.
    """
    from tqdm import tqdm

    order = {k: i for i, k in enumerate(split.image_keys())}
    keys = sorted(pred, key=lambda k: (order.get(tuple(k), len(order)), k))
    gt = [split_gt_masks(split, *k) for k in tqdm(keys, desc="GT masks", unit="img", disable=not progress)]
    if obj_ids is not None:
        wanted = {int(o) for o in obj_ids}
        gt = [[g for g in image if int(g[0]) in wanted] for image in gt]
    return detection_map(gt, [list(pred[k]) for k in keys], class_agnostic=class_agnostic)
