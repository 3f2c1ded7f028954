"""Int8 heads: the exported detector with its heads' convolutions and matrix products in 8-bit integers.

On a CPU most of a quick detector's inference time is not its backbone but its
heads: the FPN, the RPN (or RetinaNet's per-level heads), the box MLP and the
4-convolution mask head. ONNX Runtime runs those in 8-bit integers (VNNI where
the CPU has it) after static quantization: weights per output channel (int8),
activations per tensor (uint8), their ranges from the network's own outputs on a
few training images (min-max calibration). The backbone stays float32: its
depthwise convolutions lose accuracy in 8 bits (measured on lmo-like: val mask
mAP@0.5 0.790 -> 0.756 with it quantized too) and gain no time.

Measured on this project's quick detectors (1 thread, 320 x 240, 8-bit weights on a CPU
with VNNI), fp32 -> int8 heads: Mask R-CNN 34-41 -> 23-27 ms, RetinaMask 32-33 -> 18-21 ms, tiny 38-41 ->
23-25 ms, val and test mask mAP@0.5 within 0.012 of float32 on every profile
(docs/detectors.md, "int8 heads"). The float32 model stays next to it: the torch runtime,
CUDA and ``precision=fp32`` run that one.

The weights are quantized to 7 bits (ONNX Runtime's ``reduce_range``), not 8. On an x86 CPU
without VNNI (AVX2 or AVX-512 alone) ONNX Runtime multiplies uint8 activations by int8
weights with ``vpmaddubsw``, whose int16 sums of two products saturate with full 8-bit
weights. On such a CPU (AVX2 only), of float32's 20 best detections (5 on each of 4 frames)
a one-epoch Mask R-CNN's heads matched 2-4 with 8-bit weights and 19 with 7-bit ones
(RetinaMask: 17 and 19; tests/plugins/detectors/learned.py's test_int8_heads). Models whose heads were made with
8-bit weights (before this, ``weight_bits`` missing from meta.json) run in float32 on such a CPU
(:func:`saturating_cpu`), and a resumed training there makes them again in 7 bits.
"""
from __future__ import annotations

import functools
import hashlib
import itertools
import logging
import os
import platform
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import PluginError
from ..fileio import atomic_write

__all__ = ["HEAD_OPS", "BODY_PREFIX", "WEIGHT_BITS", "quantize_heads", "file_digest", "int8_status", "int8_decided",
           "held_out_map", "saturating_cpu"]

#: Operators quantized (outside the backbone's body).
HEAD_OPS = ("Conv", "Gemm")
#: ONNX node names of the backbone's body (torchvision's ``BackboneWithFPN``), which stays float32.
BODY_PREFIX = "/backbone/body/"
#: Bits of the heads' quantized weights (``reduce_range``: 7, which no x86 CPU saturates on).
WEIGHT_BITS = 7
#: /proc/cpuinfo flags of x86 CPUs whose int8 products do not saturate (VNNI's 32-bit sums).
_VNNI_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})


@functools.cache
def saturating_cpu() -> bool:
    """Whether ONNX Runtime's uint8 x int8 products saturate on this CPU with 8-bit weights:
    an x86 CPU without VNNI (flags read from /proc/cpuinfo; an x86 CPU whose flags cannot be
    read counts as one). ARM and other CPUs do not."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    except OSError:
        text = None
    return _saturates(platform.machine(), text)


def _saturates(machine: str, cpuinfo: str | None) -> bool:
    """:func:`saturating_cpu` for a machine name (``platform.machine()``) and /proc/cpuinfo's text (None: unread)."""
    if machine.lower() not in ("x86_64", "amd64", "x86", "i386", "i686"):
        return False
    for line in (cpuinfo or "").splitlines():
        if line.startswith("flags"):
            return not (_VNNI_FLAGS & set(line.split(":", 1)[-1].split()))
    return True


def file_digest(path: str | os.PathLike[str]) -> str:
    """The sha256 of a file (hex): which float32 model an int8 one was made from."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class _Images:
    """ONNX Runtime's calibration reader over (1, C, h, w) float32 inputs."""

    def __init__(self, inputs: Iterable[np.ndarray]) -> None:
        self._it = iter(inputs)
        self.count = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        x = next(self._it, None)
        if x is None:
            return None
        self.count += 1
        return {"image": np.ascontiguousarray(x, np.float32)}

    def rewind(self) -> None:  # ONNX Runtime's reader interface; one pass is all min-max needs
        pass


def quantize_heads(src: str | os.PathLike[str], dest: str | os.PathLike[str], inputs: Iterable[np.ndarray]) -> dict:
    """Write ``dest``: ``src`` (an exported detector) with its heads' Conv and Gemm in int8.

    Args:
        src: the float32 ONNX model (:func:`posekit.training.export.export_onnx`).
        dest: where the int8-heads model goes (written whole or not at all).
        inputs: calibration inputs, each (1, C, h, w) float32 in [0, 1] at the network's input size
            (:func:`posekit.training.runtime.preprocess` of training images).

    Returns:
        What meta.json records: the file's name, the float32 model's sha256, the weights' bits, the
        quantized and float32 node counts, the calibration images and the seconds taken.

    Raises:
        PluginError: no calibration input was given, the model has no backbone body (node names under
            :data:`BODY_PREFIX`) to keep in float32, or no head operator to quantize.
    """
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    t0 = time.perf_counter()
    src, dest = Path(src), Path(dest)
    inputs = iter(inputs)
    first = next(inputs, None)
    if first is None:
        raise PluginError(f"{src}: no calibration images for the int8 heads")
    quiet = logging.getLogger().level
    with tempfile.TemporaryDirectory(prefix="posekit-int8-") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        logging.getLogger().setLevel(logging.ERROR)  # the quantizer logs advice at WARNING on the root logger
        try:
            pre = Path(tmp) / "pre.onnx"
            quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
            graph = onnx.load(str(pre), load_external_data=False).graph
            ops = [n for n in graph.node if n.op_type in HEAD_OPS]
            body = [n.name for n in ops if n.name.startswith(BODY_PREFIX)]
            if not body:  # another network's layout: its backbone cannot be told apart, and would lose accuracy
                raise PluginError(f"{src}: no backbone body ({BODY_PREFIX}...) to keep in float32; only networks "
                                  "built on posekit's backbones get int8 heads")
            if len(ops) == len(body):
                raise PluginError(f"{src}: no {' or '.join(HEAD_OPS)} outside the backbone to quantize")
            reader = _Images(itertools.chain([first], inputs))
            out = Path(tmp) / "int8.onnx"
            quantize_static(str(pre), str(out), reader, quant_format=QuantFormat.QDQ, per_channel=True,
                            op_types_to_quantize=list(HEAD_OPS), nodes_to_exclude=body,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax, reduce_range=WEIGHT_BITS < 8)
            with open(out, "rb") as fh:
                atomic_write(dest, lambda dst: shutil.copyfileobj(fh, dst), binary=True)
        finally:
            logging.getLogger().setLevel(quiet)
    return {"file": dest.name, "source_sha256": file_digest(src), "ops": list(HEAD_OPS), "weight_bits": WEIGHT_BITS,
            "quantized_nodes": len(ops) - len(body), "float_nodes": len(body), "calibration_images": reader.count,
            "seconds": round(time.perf_counter() - t0, 2)}


def held_out_map(onnx_file: str | os.PathLike[str], samples, input_size: tuple[int, int], in_channels: int,
                 obj_ids, threads: int = 0) -> float:
    """Mask mAP@0.5 of an exported detector, run by ONNX Runtime, on training samples (image and masks)."""
    from ..metrics.detection import detection_map
    from .runtime import _OnnxBackend, preprocess, to_detections

    run = _OnnxBackend(Path(onnx_file), "cpu", threads)
    ids = np.asarray([int(o) for o in obj_ids], np.int64)
    gt, pred = [], []
    for s in samples:
        h, w = s.image.shape[:2]
        pred.append(to_detections(run(preprocess(s.image, input_size, in_channels)), h, w, input_size, ids))
        gt.append([(int(o), m) for o, m in zip(s.obj_ids, s.masks)])
    return float(detection_map(gt, pred).mask_map50)


def _int8_record(folder: str | os.PathLike[str], meta: dict[str, Any],
                 onnx_file: str) -> tuple[Path | None, str, bool]:
    """(the int8-heads model to run or None, why not, whether this float32 model's int8 heads were decided:
    made and there, or dropped at export)."""
    info = meta.get("int8")
    if not isinstance(info, dict) or not (info.get("file") or info.get("dropped")):
        return None, "the model was exported without int8 heads", False
    def same() -> bool:  # hashes the float32 model: only where it decides
        return info.get("source_sha256") == file_digest(Path(folder) / onnx_file)

    if int(info.get("weight_bits", 8)) > WEIGHT_BITS and saturating_cpu():
        return None, ("they were made with 8-bit weights, which saturate in ONNX Runtime on an x86 CPU without "
                      "VNNI (this one); a resumed training makes them again in 7 bits"), False

    if info.get("dropped"):
        return None, f"they were dropped at export: {info['dropped']}", same()
    path = Path(folder) / str(info["file"])
    if not path.is_file():
        return None, f"{path} is missing", False
    if not same():
        return None, f"{path} was made from another {onnx_file}", False
    return path, "", True


def int8_status(folder: str | os.PathLike[str], meta: dict[str, Any], onnx_file: str) -> tuple[Path | None, str]:
    """The folder's int8-heads model, if it is there and made from its float32 one; else None and why not."""
    return _int8_record(folder, meta, onnx_file)[:2]


def int8_decided(folder: str | os.PathLike[str], meta: dict[str, Any], onnx_file: str) -> bool:
    """Whether the folder's float32 model has had its int8 heads made: kept (and there) or dropped."""
    return _int8_record(folder, meta, onnx_file)[2]
