"""Detection files in the format of BOP's default detections (COCO style JSON).

A file is a JSON list with one entry per detection::

    {"scene_id": 48, "image_id": 1, "category_id": 5, "score": 0.98,
     "bbox": [x, y, w, h], "segmentation": {"size": [h, w], "counts": "..."},
     "time": 0.12}

``category_id`` is the object id, ``bbox`` is in pixels, ``segmentation`` is a
COCO run-length encoding (compressed: ``counts`` a string; BOP's published
files sometimes hold the uncompressed form, ``counts`` a list of run lengths,
and polygons are accepted too), ``time`` the detector's seconds for the whole
image. Reading keeps the RLE of each entry (:class:`DetectionRecord`) so that
large files stay small in memory; masks decode per image on demand.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DatasetError
from .fileio import atomic_write, load_json
from .types import Detection

__all__ = [
    "SCORE_TOLERANCE",
    "DetectionRecord",
    "mask_to_rle",
    "read_detection_records",
    "read_detections",
    "rle_to_mask",
    "write_detections",
]

#: Scores up to this far outside [0, 1] are clipped; further out is an error.
SCORE_TOLERANCE = 0.05


def _mask_api():
    from faster_coco_eval.core import mask

    return mask


def mask_to_rle(mask: np.ndarray) -> dict[str, Any]:
    """Compressed COCO RLE of an (H, W) boolean mask: ``{"size": [H, W], "counts": str}``."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {mask.shape}")
    rle = _mask_api().encode(np.asfortranarray(mask.astype(np.uint8)[:, :, None]))[0]
    counts = rle["counts"]
    return {"size": [int(mask.shape[0]), int(mask.shape[1])],
            "counts": counts.decode("ascii") if isinstance(counts, bytes) else str(counts)}


def _compressed(segm: Any, size: tuple[int, int] | None) -> dict[str, Any]:
    """Any COCO segmentation (compressed or uncompressed RLE, polygons) as a compressed RLE."""
    api = _mask_api()
    if isinstance(segm, dict):
        if "size" not in segm or "counts" not in segm:
            raise ValueError("segmentation RLE needs 'size' and 'counts'")
        h, w = (int(v) for v in segm["size"])
        counts = segm["counts"]
        if isinstance(counts, str):
            return {"size": [h, w], "counts": counts.encode("ascii")}
        if isinstance(counts, bytes):
            return {"size": [h, w], "counts": counts}
        if isinstance(counts, list):
            runs = np.asarray(counts, dtype=np.int64)
            if (runs < 0).any() or int(runs.sum()) != h * w:
                raise ValueError(f"uncompressed RLE run lengths must be >= 0 and sum to {h}x{w} = {h * w}, "
                                 f"got sum {int(runs.sum())}")
            return api.frPyObjects({"size": [h, w], "counts": [int(c) for c in counts]}, h, w)
        raise ValueError(f"segmentation 'counts' must be a string or a list, got {type(counts).__name__}")
    if isinstance(segm, list) and size is not None:  # polygons [[x1, y1, x2, y2, ...], ...]
        rles = api.frPyObjects([list(map(float, p)) for p in segm], size[0], size[1])
        return api.merge(rles) if len(rles) > 1 else rles[0]
    raise ValueError("segmentation must be an RLE {'size', 'counts'} (or polygons with a known image size)")


def rle_to_mask(rle: Mapping[str, Any]) -> np.ndarray:
    """(H, W) bool mask of a COCO RLE, compressed (``counts`` str) or not (``counts`` list)."""
    return _mask_api().decode(_compressed(dict(rle), None)).astype(bool)


@dataclass(frozen=True)
class DetectionRecord:
    """One entry of a detections file, its mask still run-length encoded.

    Attributes:
        obj_id: object id (``category_id``).
        score: confidence, clipped into [0, 1].
        bbox_xywh: box in pixels.
        rle: compressed COCO RLE (``counts`` bytes) of the mask.
        size: (H, W) of the mask.
        source: "FILE: entry N", where it came from (for error messages).

    An entry whose segmentation could not be parsed keeps the reason in
    ``rle["error"]``; :meth:`decode` raises it.
    """

    obj_id: int
    score: float
    bbox_xywh: tuple[float, float, float, float]
    rle: Mapping[str, Any]
    size: tuple[int, int]
    source: str = ""

    def decode(self) -> Detection:
        """The :class:`Detection`, its mask decoded at the RLE's size.

        Raises:
            DatasetError: the RLE does not decode (naming :attr:`source`).
        """
        if "error" in self.rle:  # found unusable when the file was read: this entry alone is bad
            raise DatasetError(f"{self.source}: bad segmentation: {self.rle['error']}")
        try:
            mask = _mask_api().decode(dict(self.rle)).astype(bool)
        except (ValueError, RuntimeError) as exc:  # the RLE library raises both for corrupt counts
            raise DatasetError(f"{self.source}: bad segmentation: {exc}") from None
        if mask.shape != tuple(self.size):
            raise DatasetError(f"{self.source}: bad segmentation: decodes to {mask.shape[1]}x{mask.shape[0]}, "
                               f"its size says {self.size[1]}x{self.size[0]}")
        return Detection(self.obj_id, self.score, mask, self.bbox_xywh)


def write_detections(
    path: str | os.PathLike[str],
    dets: Mapping[tuple[int, int], Sequence[Detection]],
    times: Mapping[tuple[int, int], float] | None = None,
) -> None:
    """Write detections per image (scene_id, im_id) as BOP default-detection JSON, atomically.

    ``times`` gives each image's detection seconds (written on each of its
    entries); images without a time get -1.
    """
    entries = []
    for (scene_id, im_id) in sorted(dets):
        time = float((times or {}).get((scene_id, im_id), -1.0))
        for det in dets[(scene_id, im_id)]:
            entries.append({
                "scene_id": int(scene_id), "image_id": int(im_id), "category_id": int(det.obj_id),
                "score": float(det.score), "bbox": [float(v) for v in det.bbox_xywh],
                "segmentation": mask_to_rle(det.mask), "time": time,
            })
    atomic_write(path, json.dumps(entries) + "\n")


def _record(entry: Any, score_tolerance: float, source: str) -> tuple[tuple[int, int], DetectionRecord, float]:
    """Parse one entry; ValueError/KeyError/TypeError say what is wrong."""
    if not isinstance(entry, dict):
        raise TypeError(f"entry must be an object, got {type(entry).__name__}")
    key = (int(entry["scene_id"]), int(entry["image_id"]))
    score = float(entry["score"])
    if not math.isfinite(score) or not (-score_tolerance <= score <= 1.0 + score_tolerance):
        raise ValueError(f"score must be in [0, 1] (up to {score_tolerance} outside is clipped), got {score}")
    segm = entry["segmentation"]
    size = tuple(int(v) for v in segm["size"]) if isinstance(segm, dict) and "size" in segm else None
    bbox = tuple(float(v) for v in entry["bbox"])
    if len(bbox) != 4 or not all(math.isfinite(v) for v in bbox) or bbox[2] < 0 or bbox[3] < 0:
        raise ValueError(f"bbox must be [x, y, w, h] with w, h >= 0, got {entry['bbox']}")
    if size is None or len(size) != 2 or min(size) <= 0:
        raise ValueError("segmentation must be an RLE with 'size' [h, w] (positive) and 'counts'")
    try:
        rle = _compressed(segm, size)
    except (ValueError, RuntimeError) as exc:
        # a bad mask is this detection's problem, not the file's: it is dropped when its image is run
        rle = {"size": list(size), "error": str(exc)}
    time = float(entry.get("time", -1.0))
    score = min(max(score, 0.0), 1.0)
    rec = DetectionRecord(int(entry["category_id"]), score, bbox, rle, size, source)  # type: ignore[arg-type]
    return key, rec, time if math.isfinite(time) else -1.0


def read_detection_records(
    path: str | os.PathLike[str], score_tolerance: float = SCORE_TOLERANCE
) -> tuple[dict[tuple[int, int], list[DetectionRecord]], dict[tuple[int, int], float]]:
    """Parse a detections file without decoding masks.

    Returns:
        (records per image (scene_id, im_id) in file order, seconds per image; an
        image's time is the largest ``time`` of its entries, -1 when absent).

    Raises:
        DatasetError: a missing or malformed file, naming the file and the entry.
    """
    path = Path(path)
    raw = load_json(path, "detections file")
    if not isinstance(raw, list):
        raise DatasetError(f"{path}: a detections file must be a JSON list of detections, got {type(raw).__name__}")
    records: dict[tuple[int, int], list[DetectionRecord]] = {}
    times: dict[tuple[int, int], float] = {}
    for index, entry in enumerate(raw):
        try:
            key, rec, time = _record(entry, score_tolerance, f"{path}: entry {index}")
        except KeyError as exc:
            raise DatasetError(f"{path}: entry {index}: missing key {exc} (needs scene_id, image_id, category_id, "
                               "score, bbox, segmentation)") from None
        except (ValueError, TypeError) as exc:
            raise DatasetError(f"{path}: entry {index}: {exc}") from None
        records.setdefault(key, []).append(rec)
        times[key] = max(times.get(key, -1.0), time)
    return records, times


def read_detections(
    path: str | os.PathLike[str], score_tolerance: float = SCORE_TOLERANCE
) -> tuple[dict[tuple[int, int], list[Detection]], dict[tuple[int, int], float]]:
    """Read a detections file, masks decoded: (detections per image, seconds per image).

    Raises:
        DatasetError: a missing or malformed file, naming the file and the entry.
    """
    records, times = read_detection_records(path, score_tolerance)
    dets = {key: [rec.decode() for rec in recs] for key, recs in records.items()}
    return dets, times
