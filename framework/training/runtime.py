"""Running a trained detector: ONNX Runtime (default) or torch, then the same post-processing.

:class:`DetectorRuntime` resizes a frame to the network's input size, runs the
inference graph (:mod:`posekit.training.export`), and turns its outputs into
:class:`~posekit.types.Detection` objects: boxes scaled back to the frame,
28 x 28 mask probabilities pasted into the frame (as torchvision's
``paste_masks_in_image``, in numpy) and thresholded, class ids mapped to the
dataset's obj_ids, empty masks dropped, sorted by score. The ONNX path imports
neither torch nor torchvision.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import PluginError
from ..threads import budget
from ..types import Detection
from .store import ONNX_FILE, WEIGHTS_FILE, load_meta

__all__ = ["DetectorRuntime", "RUNTIMES", "PRECISIONS", "to_detections", "preprocess", "paste_masks", "RawOutput"]

RUNTIMES = ("onnx", "torch")
#: Values of ``precision``: auto = the int8 heads where they run (ONNX Runtime on the CPU, the folder has them).
PRECISIONS = ("auto", "fp32", "int8")
RawOutput = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def preprocess(rgb: np.ndarray, input_size: tuple[int, int], in_channels: int) -> np.ndarray:
    """(H, W, 3) uint8 frame -> (1, C, h, w) float32 in [0, 1] at ``input_size`` = (w, h)."""
    import cv2

    w, h = input_size
    img = rgb if rgb.shape[:2] == (h, w) else cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    x = img.astype(np.float32) / 255.0
    x = x.mean(axis=2, keepdims=True) if in_channels == 1 else x
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def paste_masks(masks: np.ndarray, boxes: np.ndarray, height: int, width: int, threshold: float = 0.5) -> np.ndarray:
    """Paste box-relative mask probabilities into the image, as Mask R-CNN does.

    Each (M, M) mask is padded by one pixel and its box enlarged by (M + 2) / M
    (torchvision's ``expand_masks``), resized bilinearly to the box and thresholded.

    Args:
        masks: (N, M, M) float probabilities.
        boxes: (N, 4) x0, y0, x1, y1 in the image's pixels.
        height, width: the image size.
        threshold: probability above which a pixel is in the mask.

    Returns:
        (N, height, width) bool masks.
    """
    import cv2

    n = len(masks)
    out = np.zeros((n, height, width), bool)
    if n == 0:
        return out
    m = masks.shape[-1]
    scale = (m + 2.0) / m
    padded = np.pad(masks.astype(np.float32), ((0, 0), (1, 1), (1, 1)))
    centre = (boxes[:, :2] + boxes[:, 2:]) / 2.0
    half = (boxes[:, 2:] - boxes[:, :2]) / 2.0 * scale
    expanded = np.concatenate([centre - half, centre + half], axis=1).astype(np.int64)  # truncates as torch
    for i, (x0, y0, x1, y1) in enumerate(expanded):
        bw, bh = max(int(x1 - x0 + 1), 1), max(int(y1 - y0 + 1), 1)
        resized = cv2.resize(padded[i], (bw, bh), interpolation=cv2.INTER_LINEAR) > threshold
        ix0, iy0 = max(x0, 0), max(y0, 0)
        ix1, iy1 = min(x1 + 1, width), min(y1 + 1, height)
        if ix1 > ix0 and iy1 > iy0:
            out[i, iy0:iy1, ix0:ix1] = resized[iy0 - y0: iy1 - y0, ix0 - x0: ix1 - x0]
    return out


class _OnnxBackend:
    def __init__(self, path: Path, device: str, threads: int) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        threads = threads or budget()  # a one-thread worker's session runs on one thread, not one per core
        if threads:
            opts.intra_op_num_threads = threads
        opts.log_severity_level = 3
        providers = ["CPUExecutionProvider"]
        if device.startswith("cuda") and "CUDAExecutionProvider" in ort.get_available_providers():
            providers.insert(0, "CUDAExecutionProvider")
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=providers)
        except Exception as exc:  # noqa: BLE001 - a corrupt file is the user's input
            raise PluginError(f"{path}: ONNX Runtime cannot load it ({exc}); re-export with "
                              "`posekit train-detector` (it resumes and re-exports)") from None

    def __call__(self, x: np.ndarray) -> RawOutput:
        boxes, labels, scores, masks = self.session.run(None, {"image": x})
        return boxes, labels, scores, masks


class _TorchBackend:
    def __init__(self, path: Path, device: str, threads: int) -> None:
        import torch

        from .export import InferenceGraph
        from .train import load_weights

        if threads:
            torch.set_num_threads(threads)
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise PluginError("device cuda asked for, but torch finds no CUDA GPU; use device='cpu'")
        model, spec = load_weights(path, device)
        self.torch, self.device = torch, device
        self.graph = InferenceGraph(model, spec).to(device).eval()

    def __call__(self, x: np.ndarray) -> RawOutput:
        with self.torch.no_grad():
            out = self.graph(self.torch.from_numpy(x).to(self.device))
        return tuple(t.cpu().numpy() for t in out)  # type: ignore[return-value]


class DetectorRuntime:
    """A trained detector folder, loaded for inference.

    Args:
        model_dir: folder with meta.json and model.onnx / weights.pt.
        runtime: ``"onnx"`` (ONNX Runtime) or ``"torch"``.
        device: ``"cpu"`` or ``"cuda"``.
        threads: intra-op threads (0: the runtime's default).
        precision: ``"fp32"``; ``"int8"``: the folder's int8-heads model (:mod:`.quantize`; ONNX
            Runtime on the CPU only); ``"auto"``: int8 where it can run and the folder has it
            (made from its model.onnx), else fp32. :attr:`precision` says which runs.
    """

    def __init__(self, model_dir: str | os.PathLike[str], runtime: str = "onnx", device: str = "cpu",
                 threads: int = 0, precision: str = "auto") -> None:
        if runtime not in RUNTIMES:
            raise PluginError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
        if precision not in PRECISIONS:
            raise PluginError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.path = Path(model_dir)
        self.meta: dict[str, Any] = load_meta(self.path)
        self.runtime = runtime
        self.obj_ids = np.array([int(o) for o in self.meta["obj_ids"]], dtype=np.int64)
        self.input_size = (int(self.meta["input_size"][0]), int(self.meta["input_size"][1]))
        self.in_channels = int(self.meta.get("in_channels", 3))
        file = self.path / (ONNX_FILE if runtime == "onnx" else WEIGHTS_FILE)
        #: The precision that runs: "fp32" or "int8" (the heads; see :mod:`.quantize`).
        self.precision = "fp32"
        if precision != "fp32":
            int8 = self._int8(runtime, device, precision == "int8")
            if int8 is not None:
                file, self.precision = int8, "int8"
        if not file.is_file():
            raise PluginError(f"{file}: missing from the trained detector folder; retrain or re-export it "
                              "with `posekit train-detector`")
        backend = _OnnxBackend if runtime == "onnx" else _TorchBackend
        self._run = backend(file, device, threads)
        self._file, self._device, self._threads = file, device, threads
        self._fp32: _OnnxBackend | None = None  # the float32 session, made if the int8 one fails on a frame
        #: Detections the network keeps per image (its spec's ``max_detections``, fixed at training).
        self.max_detections = int(self.meta.get("spec", {}).get("max_detections", 100))
        self._warned = False

    def _int8(self, runtime: str, device: str, required: bool) -> Path | None:
        """The int8-heads model to run, or None (fp32); ``required``: an error instead of None."""
        from .quantize import int8_status

        if runtime != "onnx" or not str(device).startswith("cpu"):
            if required:
                raise PluginError(f"precision int8 runs in ONNX Runtime on the CPU, not runtime {runtime!r} on "
                                  f"device {device!r}; use precision fp32 (or auto) there")
            return None
        path, why = int8_status(self.path, self.meta, ONNX_FILE)
        if path is None and required:
            raise PluginError(f"{self.path}: no int8 heads to run ({why}); run `posekit train-detector` again "
                              "with the same --out (it finds the training finished and writes them), or use "
                              "precision fp32")
        return path

    def raw(self, rgb: np.ndarray) -> RawOutput:
        """The graph's outputs for one (H, W, 3) uint8 frame, in input-size pixels."""
        x = preprocess(rgb, self.input_size, self.in_channels)
        try:
            return self._run(x)
        except Exception as exc:  # noqa: BLE001 - ONNX Runtime's own error types; float32 answers instead
            if self.precision != "int8":
                raise
            if self._fp32 is None:
                warnings.warn(f"{self._file}: ONNX Runtime failed on a frame with the int8 heads ({exc}); that "
                              f"frame, and any other it fails on, runs the float32 {ONNX_FILE}", stacklevel=2)
                self._fp32 = _OnnxBackend(self.path / ONNX_FILE, self._device, self._threads)
            return self._fp32(x)

    def detect(self, rgb: np.ndarray, *, score_threshold: float = 0.3, mask_threshold: float = 0.5,
               max_detections: int | None = None) -> list[Detection]:
        """Detections in an (H, W, 3) uint8 frame, masks at its size, sorted by score.

        ``max_detections``: the best that many; None: all the network keeps (its spec's
        ``max_detections``, fixed at training; asking for more warns once).
        """
        height, width = rgb.shape[:2]
        kept = self.max_detections
        if max_detections is None:
            max_detections = kept
        elif max_detections > kept and not self._warned:
            self._warned = True
            warnings.warn(f"{self.path}: the network keeps at most {kept} detections per image (trained with "
                          f"max_detections={kept}), fewer than the {max_detections} asked for; train with "
                          f"--param train.max_detections={max_detections} for more", stacklevel=2)
        return to_detections(self.raw(rgb), height, width, self.input_size, self.obj_ids, score_threshold,
                             mask_threshold, max_detections)


def to_detections(raw: RawOutput, height: int, width: int, input_size: tuple[int, int], obj_ids: np.ndarray,
                  score_threshold: float = 0.0, mask_threshold: float = 0.5,
                  max_detections: int | None = None) -> list[Detection]:
    """The graph's outputs (in ``input_size`` pixels) as Detections of a (height, width) frame, best first.

    Boxes scaled to the frame, masks pasted at its size and thresholded, class k + 1 as ``obj_ids[k]``;
    detections below ``score_threshold``, with an empty mask or an unknown class are dropped.
    """
    boxes, labels, scores, masks = raw
    keep = np.flatnonzero(scores >= score_threshold)
    keep = keep[np.argsort(-scores[keep], kind="stable")][:max_detections]
    sx, sy = width / input_size[0], height / input_size[1]
    full_boxes = boxes[keep].astype(np.float64) * np.array([sx, sy, sx, sy])
    full_boxes = np.clip(full_boxes, 0, [width, height, width, height])
    pasted = paste_masks(masks[keep, 0], full_boxes, height, width, mask_threshold)
    out = []
    for box, label, score, mask in zip(full_boxes, labels[keep], scores[keep], pasted):
        if not mask.any() or not 1 <= label <= len(obj_ids):
            continue
        x0, y0, x1, y1 = box
        out.append(Detection(int(obj_ids[label - 1]), float(np.clip(score, 0.0, 1.0)), mask,
                             (x0, y0, x1 - x0, y1 - y0)))
    return out
