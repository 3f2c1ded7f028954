"""Pictures of frames, masks and poses (uint8 RGB arrays in, uint8 RGB arrays out).

Inputs are never modified; each function returns a new image.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .types import CameraIntrinsics, Mesh, Pose

__all__ = ["depth_colormap", "overlay_masks", "outline_masks", "draw_pose", "draw_detections", "tile", "palette"]


def palette(n: int) -> np.ndarray:
    """(n, 3) uint8 distinct colours (golden-ratio hues, full saturation)."""
    import cv2

    hues = (np.arange(n) * 0.618033988749895 % 1.0 * 180).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 220, np.uint8), np.full(n, 255, np.uint8)], -1)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def depth_colormap(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8: depth through the turbo colour map, near blue to far red; 0 (missing) black.

    The range is ``lo``..``hi`` mm, by default the 1st..99th percentile of the valid depths.
    """
    import cv2

    d = np.asarray(depth, np.float32)
    valid = d > 0
    out = np.zeros((*d.shape, 3), np.uint8)
    if not valid.any():
        return out
    vals = d[valid]
    lo = float(np.percentile(vals, 1)) if lo is None else float(lo)
    hi = float(np.percentile(vals, 99)) if hi is None else float(hi)
    scaled = np.clip((d - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    gray = np.round(scaled * 255).astype(np.uint8)
    colored = cv2.applyColorMap(gray, cv2.COLORMAP_TURBO)[:, :, ::-1]
    out[valid] = colored[valid]
    return out


def _as_rgb(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {img.dtype}")
    return img


def overlay_masks(rgb: np.ndarray, masks: Sequence[np.ndarray], alpha: float = 0.5,
                  colors: Sequence[Sequence[int]] | None = None) -> np.ndarray:
    """``rgb`` with each (H, W) bool mask blended in its colour: ``(1 - alpha) * rgb + alpha * colour``.

    Later masks are drawn over earlier ones. ``colors`` default to :func:`palette`.
    """
    out = _as_rgb(rgb).astype(np.float32).copy()
    cols = np.asarray(colors if colors is not None else palette(len(masks)), np.float32).reshape(-1, 3)
    for mask, col in zip(masks, cols):
        m = np.asarray(mask, bool)
        if m.shape != out.shape[:2]:
            raise ValueError(f"mask shape {m.shape} does not match the image {out.shape[:2]}")
        out[m] = (1.0 - alpha) * out[m] + alpha * col
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def draw_pose(rgb: np.ndarray, mesh: Mesh, pose: Pose, camera: CameraIntrinsics,
              color: Sequence[int] = (0, 255, 0), thickness: int = 2) -> np.ndarray:
    """``rgb`` with the outline of ``mesh`` at ``pose`` drawn: the contour of its rendered silhouette.

    Nothing is drawn if the model is entirely outside the image or behind the camera.
    """
    import cv2

    from .render import render_depth

    out = np.ascontiguousarray(_as_rgb(rgb)).copy()
    if out.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"image is {out.shape[1]}x{out.shape[0]}, camera is {camera.width}x{camera.height}")
    v = pose.apply(mesh.vertices)
    roi = None
    if (v[:, 2] > 1.0).all():
        uv = camera.project(v)
        x0, y0 = np.floor(uv.min(0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 2
        roi = (int(x0), int(y0), int(x1), int(y1))
    silhouette = (render_depth(mesh, pose, camera, roi=roi) > 0).astype(np.uint8)
    contours, _ = cv2.findContours(silhouette, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, tuple(int(c) for c in color), int(thickness), cv2.LINE_AA)
    return out


def draw_detections(rgb: np.ndarray, detections: Sequence[Any], right: Sequence[bool],
                    thickness: int = 2) -> np.ndarray:
    """``rgb`` with each detection's mask outline and ``obj_id:score`` label, green where ``right``, red where not."""
    return outline_masks(rgb, [det.mask for det in detections], [f"{d.obj_id}:{d.score:.2f}" for d in detections],
                         [(40, 220, 40) if ok else (235, 40, 40) for ok in right], thickness, font_scale=0.4)


def outline_masks(rgb: np.ndarray, masks: Sequence[np.ndarray], labels: Sequence[str] | None = None,
                  colors: Sequence[Sequence[int]] | None = None, thickness: int = 1,
                  font_scale: float = 0.35) -> np.ndarray:
    """``rgb`` with each (H, W) bool mask's outline in its colour (:func:`palette` by default), and
    its label, if given, at the mask's top-left corner. Empty masks are skipped."""
    import cv2

    out = np.ascontiguousarray(_as_rgb(rgb)).copy()
    cols = np.asarray(colors if colors is not None else palette(len(masks)), np.uint8).reshape(-1, 3)
    kernel = np.ones((2 * thickness + 1, 2 * thickness + 1), np.uint8)
    for k, (mask, col) in enumerate(zip(masks, cols)):
        m = np.asarray(mask, bool)
        if m.shape != out.shape[:2]:
            raise ValueError(f"mask shape {m.shape} does not match the image {out.shape[:2]}")
        if not m.any():
            continue
        out[m & ~(cv2.erode(m.astype(np.uint8), kernel) > 0)] = col
        if labels is not None:
            ys, xs = np.nonzero(m)
            cv2.putText(out, labels[k], (int(xs.min()), max(int(ys.min()) - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                        font_scale, tuple(int(c) for c in col), 1, cv2.LINE_AA)
    return out


def tile(images: Sequence[np.ndarray], cols: int, labels: Sequence[str] | None = None,
         gap: int = 4, background: int = 255) -> np.ndarray:
    """One (H, W, 3) uint8 grid of ``images`` (gray ones made RGB), ``cols`` per row, each optionally labelled.

    Cells take the size of the largest image; smaller images sit at the top left
    of their cell. A label is written in the top-left corner on a dark strip.
    """
    import cv2

    if not images:
        raise ValueError("tile needs at least one image")
    if cols < 1:
        raise ValueError(f"cols must be >= 1, got {cols}")
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"{len(labels)} labels for {len(images)} images")
    imgs = [_as_rgb(i) for i in images]
    ch, cw = max(i.shape[0] for i in imgs), max(i.shape[1] for i in imgs)
    rows = -(-len(imgs) // cols)
    out = np.full((rows * ch + (rows - 1) * gap, cols * cw + (cols - 1) * gap, 3), background, np.uint8)
    for k, img in enumerate(imgs):
        r, c = divmod(k, cols)
        y, x = r * (ch + gap), c * (cw + gap)
        cell = np.ascontiguousarray(img).copy()
        if labels is not None and labels[k]:
            (tw, th), base = cv2.getTextSize(labels[k], cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
            cell[: th + base + 6, : tw + 8] = (cell[: th + base + 6, : tw + 8] * 0.3).astype(np.uint8)
            cv2.putText(cell, labels[k], (4, th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        out[y : y + img.shape[0], x : x + img.shape[1]] = cell
    return out
