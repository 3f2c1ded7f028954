"""The networks of trainable detectors: their spec, the architecture interface, shared parts.

posekit knows an architecture only through the :class:`~posekit.hookspecs.Trainable`
capability of a detector plugin's record: ``Trainable.architecture`` names an
:class:`Architecture` object (``"module:attr"``), which builds the network and
runs its inference head. Mask R-CNN and RetinaMask live in their plugin
packages (``posekit.plugins.detectors.maskrcnn``, ``.retinamask``), each model
with its builder; a third party's package registers its own the same way.

A :class:`ModelSpec` says everything needed to rebuild a network (it is stored
with the weights). The backbones, their input normalisation and their FPN are
in :mod:`posekit.training.backbones`; this module holds the parts several
architectures share (the anchor generator, a Mask R-CNN mask branch).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from torch import Tensor, nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor

from ..errors import PluginError
from .anchors import ASPECT_RATIOS
from .backbones import BACKBONES
from .roi_pool import BagRoIAlign

__all__ = ["ModelSpec", "Architecture", "architecture", "build_model", "anchor_generator", "mask_branch"]


def _trainable(detector: str):
    from ..manager import get_trainable

    return get_trainable(detector).trainable


@dataclass(frozen=True)
class ModelSpec:
    """Everything that defines a network's architecture (stored in meta.json).

    Attributes:
        detector: the trainable detector plugin whose architecture this is (e.g. ``"maskrcnn"``).
        num_classes: object classes (without background); class k + 1 is obj_ids[k].
        backbone: a key of :data:`~posekit.training.backbones.BACKBONES`, or one of the
            backbones the architecture builds itself (its record's ``backbones``).
        in_channels: 3 (RGB) or 1 (gray datasets such as ITODD).
        input_size: (width, height) of the network input in pixels.
        levels: FPN levels P_l used (stride 2**l px), consecutive, within the architecture's range.
        anchor_sizes: per level, the anchor sizes in pixels.
        norm: ``"gn"`` (GroupNorm), ``"bn"`` or ``"frozen_bn"``.
        trainable_stages: of the body's stem and 4 stages, how many (from the top) are trained; 5: all.
        fpn_channels: FPN width (256 for ResNets; 64 for tiny).
        light_heads: smaller heads (2 convs instead of 4, a narrower box MLP) for CPU.
        mask_convs: convolutions of :func:`mask_branch`'s head (0: 2 with ``light_heads``, else 4).
        box_width: units of a two-stage detector's box MLP (0: 128 with ``light_heads``, else 1024).
        box_head_norm: ``"none"`` (torchvision's box MLP) or ``"layer"`` (LayerNorm before each of
            its two ReLUs, which keeps its units alive under AdamW; see ``TrainConfig.box_head_norm``).
            A two-stage detector's setting; one-stage ones ignore it.
        max_detections: detections kept per image after NMS.
        score_floor: detections below this score are dropped inside the network.
        box_batch: RoIs sampled per image to train a two-stage box head (a quarter positive,
            which also train its mask head).
        mask_batch: boxes per image that train a one-stage detector's mask head.
        rpn_post_nms_train, rpn_post_nms_test: proposals kept by a region proposal network.
        pool_from: the lowest body level RoIAlign pools from, below the lowest anchor level
            (the FPN then also builds P_pool_from up to it, for the RoI heads only; the anchors
            stay on ``levels``); 0: the lowest anchor level (models trained before 2026-12-23).
    """

    detector: str
    num_classes: int
    backbone: str = "resnet18"
    in_channels: int = 3
    input_size: tuple[int, int] = (512, 384)
    levels: tuple[int, ...] = (2, 3, 4, 5, 6)
    anchor_sizes: tuple[tuple[float, ...], ...] = ()
    norm: str = "gn"
    trainable_stages: int = 5
    fpn_channels: int = 256
    light_heads: bool = False
    mask_convs: int = 0
    box_width: int = 0
    box_head_norm: str = "none"
    max_detections: int = 100
    score_floor: float = 0.05
    box_batch: int = 512
    mask_batch: int = 64
    rpn_post_nms_train: int = 2000
    rpn_post_nms_test: int = 1000
    aspect_ratios: tuple[float, ...] = field(default=ASPECT_RATIOS)
    pool_from: int = 0

    def __post_init__(self) -> None:
        trainable = _trainable(self.detector)  # PluginError naming the trainable detectors
        allowed = trainable.backbones or tuple(BACKBONES)
        if self.backbone not in allowed:
            raise PluginError(f"unknown backbone {self.backbone!r} for {self.detector}; "
                              f"use one of {', '.join(allowed)}")
        if self.in_channels not in (1, 3):
            raise PluginError(f"in_channels must be 1 or 3, got {self.in_channels}")
        if self.norm not in ("gn", "bn", "frozen_bn"):
            raise PluginError(f"norm must be gn, bn or frozen_bn, got {self.norm!r}")
        if self.box_head_norm not in ("none", "layer"):
            raise PluginError(f"box_head_norm must be none or layer, got {self.box_head_norm!r}")
        if not 0 <= self.mask_convs <= 8 or self.box_width < 0:
            raise PluginError(f"mask_convs must be 0 to 8 and box_width >= 0, got {self.mask_convs}, {self.box_width}")
        if not 0 <= self.trainable_stages <= 5:
            raise PluginError(f"trainable_stages must be 0 to 5 (stem + 4 stages), got {self.trainable_stages}")
        levels = tuple(int(v) for v in self.levels)
        if not levels or list(levels) != list(range(levels[0], levels[-1] + 1)) or levels[0] < 2 or levels[0] > 5:
            raise PluginError(f"levels must be consecutive, starting at 2..5, got {self.levels}")
        lo, hi = trainable.levels
        if levels[0] < lo or levels[-1] > hi:
            raise PluginError(f"{self.detector} builds FPN levels P{lo} up to P{hi}, got {self.levels}")
        if self.pool_from and not lo <= int(self.pool_from) <= levels[0]:
            raise PluginError(f"pool_from must be 0 or a level from P{lo} up to the lowest anchor level "
                              f"P{levels[0]}, got {self.pool_from}")
        sizes = self.anchor_sizes or tuple(tuple(4.0 * 2.0**lv * 2.0 ** (k / 3) for k in range(3)) for lv in levels)
        if len(sizes) != len(levels):
            raise PluginError(f"need one anchor size tuple per level: {len(levels)} levels, {len(sizes)} tuples")
        object.__setattr__(self, "levels", levels)
        object.__setattr__(self, "pool_from", int(self.pool_from))
        object.__setattr__(self, "anchor_sizes", tuple(tuple(float(s) for s in t) for t in sizes))
        object.__setattr__(self, "input_size", (int(self.input_size[0]), int(self.input_size[1])))
        object.__setattr__(self, "aspect_ratios", tuple(float(a) for a in self.aspect_ratios))

    @property
    def mask_depth(self) -> int:
        """Convolutions of the mask head (``mask_convs``, or what ``light_heads`` implies)."""
        return self.mask_convs or (2 if self.light_heads else 4)

    @property
    def box_units(self) -> int:
        """Units of the box MLP (``box_width``, or what ``light_heads`` implies)."""
        return self.box_width or (128 if self.light_heads else 1024)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for key in ("input_size", "levels", "aspect_ratios"):
            out[key] = list(out[key])
        out["anchor_sizes"] = [list(s) for s in self.anchor_sizes]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelSpec:
        known = {f.name for f in fields(cls)}
        args = {k: v for k, v in data.items() if k in known}
        for key in ("input_size", "levels", "aspect_ratios"):
            if key in args:
                args[key] = tuple(args[key])
        if "anchor_sizes" in args:
            args["anchor_sizes"] = tuple(tuple(s) for s in args["anchor_sizes"])
        return cls(**args)

    @property
    def backbone_levels(self) -> tuple[int, ...]:
        """Anchor levels that come from the body's stages (P2-P5)."""
        return tuple(lv for lv in self.levels if lv <= 5)

    @property
    def pool_levels(self) -> tuple[int, ...]:
        """The body levels the FPN builds and RoIAlign pools from: from ``pool_from`` (or the lowest
        anchor level) up to the highest body anchor level."""
        body = self.backbone_levels
        return tuple(range(self.pool_from or body[0], body[-1] + 1))

    @property
    def pool_only_levels(self) -> tuple[int, ...]:
        """The levels the FPN builds for RoIAlign alone, below the anchors (empty: none)."""
        return self.pool_levels[:len(self.pool_levels) - len(self.backbone_levels)]

    @property
    def pool_features(self) -> tuple[str, ...]:
        """Names of the FPN outputs RoIAlign pools from (``pool_levels`` as "2".."5")."""
        return tuple(str(lv) for lv in self.pool_levels)

    @property
    def anchor_features(self) -> tuple[str, ...]:
        """Names of the FPN outputs that carry anchors, in order (body levels "2".."5", then "p6", ...)."""
        return tuple(str(lv) if lv <= 5 else f"p{lv}" for lv in self.levels)

    def anchor_maps(self, features: Mapping[str, Tensor]) -> OrderedDict[str, Tensor]:
        """The FPN outputs with anchors: all of them, unless the FPN has levels for RoIAlign only."""
        if not self.pool_only_levels:
            return OrderedDict(features)
        return OrderedDict((name, features[name]) for name in self.anchor_features)


class Architecture(ABC):
    """A trainable detector's network: what its plugin package gives ``posekit.training``.

    The record's :class:`~posekit.hookspecs.Trainable` names an instance of a subclass
    (``"module:attr"``). Training calls :meth:`build` and then the network itself, as
    torchvision's detection models: ``model(images, targets)`` in train mode returns a
    dict of losses (targets hold ``boxes`` x0, y0, x1, y1 in pixels, ``labels`` k + 1
    for the k-th object id, ``masks`` (N, H, W) uint8). Validation calls it in eval
    mode (``model(images)``: per image ``boxes``, ``labels``, ``scores`` and ``masks``
    (N, 1, H, W) probabilities at the image's size). Export and inference run
    :meth:`detect`, the head of the inference graph both runtimes execute.

    An architecture that builds its FPN with :func:`~posekit.training.backbones.build_backbone`,
    pools RoIs with :func:`mask_branch` or ``spec.pool_features`` and gives its anchor heads only
    ``spec.anchor_maps(features)`` sets :attr:`pools_below_anchors`: training then lets its
    RoI heads pool from a finer level than its lowest anchor level (``ModelSpec.pool_from``).
    """

    #: Whether the network honours ``ModelSpec.pool_from`` (see above).
    pools_below_anchors: bool = False

    @abstractmethod
    def build(self, spec: ModelSpec) -> nn.Module:
        """The network of ``spec``, randomly initialised (or from packaged weights; never a download).

        The module must have a torchvision-style ``transform`` whose ``image_mean`` and
        ``image_std`` give the input normalisation (the inference graph applies them).
        """

    @abstractmethod
    def detect(self, model: nn.Module, images: ImageList) -> list[dict[str, Tensor]]:
        """Detections of the eval-mode ``model`` on normalised, padded ``images``.

        Returns:
            Per image: ``boxes`` (N, 4) x0, y0, x1, y1 in the input's pixels, ``labels``
            (N,) int64, ``scores`` (N,) in [0, 1] and ``masks`` (N, 1, M, M) probabilities
            inside each box (M = 28 for Mask R-CNN's head). Must trace to ONNX (opset 17).
        """


def architecture(detector: str) -> Architecture:
    """The :class:`Architecture` of trainable detector ``detector`` (imported as its record says).

    Raises:
        PluginError: not a trainable detector, or its architecture cannot be imported.
    """
    from ..manager import get_trainable, import_object

    record = get_trainable(detector)
    found = import_object(record.trainable.architecture, record)
    if not isinstance(found, Architecture):
        raise PluginError(f"trainable detector {detector!r} (from {record.distribution!r}): "
                          f"{record.trainable.architecture!r} is a {type(found).__name__}, "
                          "not an instance of posekit.training.models.Architecture")
    return found


def build_model(spec: ModelSpec) -> nn.Module:
    """The network of ``spec``, built by its architecture (no download, ever)."""
    return architecture(spec.detector).build(spec)


# -- parts several architectures share ------------------------------------------------
def anchor_generator(spec: ModelSpec) -> AnchorGenerator:
    """Anchors of ``spec``: its sizes per level, its aspect ratios at every level."""
    return AnchorGenerator(spec.anchor_sizes, (spec.aspect_ratios,) * len(spec.levels))


def mask_branch(spec: ModelSpec) -> tuple[BagRoIAlign, nn.Module, nn.Module]:
    """Mask R-CNN's mask branch on the body's FPN levels: RoIAlign (14 x 14), conv head, 28 x 28 predictor.

    Returns:
        (roi pool, head, predictor); the predictor has ``spec.num_classes + 1`` outputs.
    """
    pool = BagRoIAlign(featmap_names=list(spec.pool_features), output_size=14, sampling_ratio=2)
    width = spec.fpn_channels
    layers = (width,) * spec.mask_depth
    # No normalisation on RoI batches: GroupNorm there exports to an ONNX Reshape that
    # fails on zero detections, and Mask R-CNN's original mask head has none either.
    head = MaskRCNNHeads(width, layers, 1, norm_layer=None)
    predictor = MaskRCNNPredictor(layers[-1], layers[-1], spec.num_classes + 1)
    return pool, head, predictor
