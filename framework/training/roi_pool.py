"""RoIAlign for training as one weighted gather (``embedding_bag``) over all FPN levels.

torchvision's CPU ``roi_align`` backward walks every RoI, channel and sample in a scalar
loop; in a CPU training step of a light Mask R-CNN it was a fifth of the time (forward,
backward and the per-level scatter together). Here each output bin is the weighted sum
of ``4 * sampling_ratio**2`` feature rows (four bilinear corners per sample point): one
:func:`torch.nn.functional.embedding_bag` over a channels-last table of every level,
whose forward and backward run vectorised over the channels, on CPU and CUDA alike.

It computes torchvision's ``roi_align(..., aligned=False)`` with a fixed
``sampling_ratio`` (the same sample points, the same border rule: a sample more than one
pixel outside the map counts zero, one inside that margin takes the border value), so
a network trained with it runs unchanged through torchvision's op at inference and in
its ONNX export (the ``RoiAlign`` operator). Outside training it *is* torchvision's op,
except that the exported graph puts the levels' results back in RoI order with one
gather instead of torchvision's per-level scatter of the whole output (:func:`merge_levels`).
"""
from __future__ import annotations

import torch
import torchvision
from torch import Tensor
from torch.nn import functional as F
from torchvision.ops import MultiScaleRoIAlign, roi_align
from torchvision.ops import poolers

__all__ = ["BagRoIAlign", "roi_align_bag", "merge_levels"]


def _axis(start: Tensor, length: Tensor, size: Tensor, steps: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per RoI and sample along one axis: low and high cell, and their bilinear weights (0 outside)."""
    c = start[:, None] + length[:, None] * steps[None, :]
    size = size[:, None].to(c.dtype)
    valid = ((c >= -1) & (c <= size)).to(c.dtype)
    c = c.clamp(min=0)
    lo = torch.minimum(c.floor(), size - 1)
    c = torch.where(lo >= size - 1, lo, c)
    hi = torch.minimum(lo + 1, size - 1)
    frac = c - lo
    return lo.long(), hi.long(), (1 - frac) * valid, frac * valid


def roi_align_bag(features: list[Tensor], rois: Tensor, levels: Tensor, scales: list[float],
                  output_size: tuple[int, int], sampling_ratio: int) -> Tensor:
    """RoIAlign of ``rois`` on ``features[levels[i]]``, as torchvision's with ``aligned=False``.

    Args:
        features: per level, ``[B, C, H_l, W_l]`` (the same C and dtype).
        rois: ``[N, 5]``: batch index, x1, y1, x2, y2 in image coordinates.
        levels: ``[N]`` level index of each RoI.
        scales: per level, feature size over image size.
        output_size: (height, width) of the output bins.
        sampling_ratio: sample points per bin along each axis (> 0).

    Returns:
        ``[N, C, output_size[0], output_size[1]]``; gradients flow to ``features`` only.
    """
    if sampling_ratio <= 0:
        raise ValueError(f"sampling_ratio must be > 0 for this RoIAlign, got {sampling_ratio}")
    ph, pw = output_size
    rois = rois.detach()
    n, channels = rois.shape[0], features[0].shape[1]
    device, dtype = rois.device, features[0].dtype
    cdtype = torch.promote_types(dtype, torch.float32)  # coordinates: never in half precision
    heights = torch.tensor([f.shape[2] for f in features], device=device)
    widths = torch.tensor([f.shape[3] for f in features], device=device)
    rows = torch.tensor([0] + [f.shape[0] * f.shape[2] * f.shape[3] for f in features], device=device)
    offsets = rows.cumsum(0)[:-1]
    scale = torch.tensor(scales, dtype=cdtype, device=device)[levels]
    h, w, off = heights[levels], widths[levels], offsets[levels]

    x1, y1 = rois[:, 1].to(cdtype) * scale, rois[:, 2].to(cdtype) * scale
    rw = (rois[:, 3].to(cdtype) * scale - x1).clamp(min=1.0)
    rh = (rois[:, 4].to(cdtype) * scale - y1).clamp(min=1.0)
    sy, sx = ph * sampling_ratio, pw * sampling_ratio
    ylo, yhi, wylo, wyhi = _axis(y1, rh, h, (torch.arange(sy, device=device, dtype=cdtype) + 0.5) / sy)
    xlo, xhi, wxlo, wxhi = _axis(x1, rw, w, (torch.arange(sx, device=device, dtype=cdtype) + 0.5) / sx)

    # Four corners per sample point: (ylo, xlo), (ylo, xhi), (yhi, xlo), (yhi, xhi).
    iy = torch.stack((ylo, ylo, yhi, yhi), -1)[:, :, None, :]
    ix = torch.stack((xlo, xhi, xlo, xhi), -1)[:, None, :, :]
    wy = torch.stack((wylo, wylo, wyhi, wyhi), -1)[:, :, None, :]
    wx = torch.stack((wxlo, wxhi, wxlo, wxhi), -1)[:, None, :, :]
    base = off + rois[:, 0].long() * h * w
    index = base[:, None, None, None] + iy * w[:, None, None, None] + ix          # [N, sy, sx, 4]
    weight = wy * wx / (sampling_ratio * sampling_ratio)
    r = sampling_ratio

    def by_bin(t: Tensor) -> Tensor:
        """The samples of each bin together: [N, ph, r, pw, r, 4] -> [N * ph * pw, r * r * 4]."""
        return t.reshape(n, ph, r, pw, r, 4).permute(0, 1, 3, 2, 4, 5).reshape(n * ph * pw, r * r * 4)

    index, weight = by_bin(index), by_bin(weight)
    table = torch.cat([f.permute(0, 2, 3, 1).reshape(-1, channels) for f in features])
    out = F.embedding_bag(index, table, per_sample_weights=weight.to(dtype), mode="sum")
    return out.reshape(n, ph, pw, channels).permute(0, 3, 1, 2)


def merge_levels(features: list[Tensor], rois: Tensor, levels: Tensor, scales: list[float],
                 output_size: tuple[int, int], sampling_ratio: int) -> Tensor:
    """torchvision's ``roi_align`` of each level's RoIs, put back in RoI order by one gather.

    The same values as :class:`~torchvision.ops.MultiScaleRoIAlign`; its traced graph
    instead zero-fills the output and scatters every level's result into it, with an
    index expanded to every channel and bin. In a light Mask R-CNN's ONNX Runtime inference
    (320x240, 1 thread) the two pools' scatters took 21 of 128 ms, and the gather saved 16 ms.
    """
    parts, order = [], []
    for level, (feature, scale) in enumerate(zip(features, scales)):
        idx = torch.where(levels == level)[0]
        parts.append(roi_align(feature, rois[idx], list(output_size), spatial_scale=scale,
                               sampling_ratio=sampling_ratio).to(features[0].dtype))
        order.append(idx)
    return torch.cat(parts)[torch.argsort(torch.cat(order))]


class BagRoIAlign(MultiScaleRoIAlign):
    """torchvision's :class:`~torchvision.ops.MultiScaleRoIAlign`, pooled by :func:`roi_align_bag` in training.

    In eval mode it is the parent unchanged; while tracing for export, the levels are merged
    by :func:`merge_levels` (the same values, a cheaper graph).
    """

    def forward(self, x: dict[str, Tensor], boxes: list[Tensor], image_shapes: list[tuple[int, int]]) -> Tensor:
        tracing = torchvision._is_tracing()
        if (not self.training and not tracing) or torch.jit.is_scripting() or self.sampling_ratio <= 0:
            return super().forward(x, boxes, image_shapes)
        feats = poolers._filter_input(x, self.featmap_names)
        if self.scales is None or self.map_levels is None:
            self.scales, self.map_levels = poolers._setup_scales(feats, image_shapes, self.canonical_scale,
                                                                 self.canonical_level)
        rois = poolers._convert_to_roi_format(boxes)
        if len(feats) == 1:
            levels = torch.zeros(rois.shape[0], dtype=torch.long, device=rois.device)
        else:
            levels = self.map_levels(boxes)
        pool = merge_levels if tracing else roi_align_bag
        return pool(feats, rois, levels, self.scales, tuple(self.output_size), self.sampling_ratio)
