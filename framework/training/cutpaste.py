"""Cut-and-paste training images (the paper's augmentation).

Object crops (an RGB patch and its exact mask) come from rendered images: the
dataset's ``train_pbr`` renders, its validation images, or renders of its models
made here (:func:`crops_from_split`, :func:`render_crops`). Each training image
pastes up to ``max_objects`` of them, with a random in-plane rotation, scale and
position, onto a background (a user's photos; else the dataset's scenes with the
objects inpainted away, or a procedural image: gradients, value noise,
checkerboards, shapes), on which random rendered primitives are pasted
unlabelled as distractors. Later pastes occlude earlier ones: the instance map
is updated pixel by pixel, and an instance left with too little visible area is
dropped from the labels. Every image is a pure function of ``(seed, index)``, so
10,000 images need no disk and the validation images are fixed.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import TrainingError

if TYPE_CHECKING:
    from .augment import Randomiser

__all__ = [
    "Crop",
    "Sample",
    "Placement",
    "CutPasteGenerator",
    "BackgroundSource",
    "compose",
    "procedural_background",
    "inpaint_objects",
    "primitive_meshes",
    "clutter_meshes",
    "crops_from_split",
    "render_crops",
]

_IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


@dataclass(frozen=True)
class Crop:
    """One object cut from an image.

    Attributes:
        obj_id: the dataset's object id.
        rgb: (h, w, 3) uint8 patch (the object's box in the source image).
        mask: (h, w) bool, the object's visible pixels in the patch.
        source_width: width in pixels of the image it was cut from (sets its scale).
    """

    obj_id: int
    rgb: np.ndarray
    mask: np.ndarray
    source_width: int


@dataclass(frozen=True)
class Sample:
    """One training image at the network's input size.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        instance_map: (H, W) int16, index of the visible instance per pixel, -1 for none.
        obj_ids: (N,) int64 object id of each instance index.
    """

    image: np.ndarray
    instance_map: np.ndarray
    obj_ids: np.ndarray

    @property
    def masks(self) -> np.ndarray:
        """(N, H, W) bool visible masks."""
        return self.instance_map[None] == np.arange(len(self.obj_ids), dtype=np.int16)[:, None, None]

    def boxes(self) -> np.ndarray:
        """(N, 4) float32 tight boxes x0, y0, x1, y1 (exclusive ends) of the masks, pixels."""
        out = np.zeros((len(self.obj_ids), 4), np.float32)
        for i, m in enumerate(self.masks):
            ys, xs = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
            out[i] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
        return out


@dataclass(frozen=True)
class Placement:
    """Where a crop goes: centre (x, y) in pixels, scale factor, rotation in degrees, colour gain.

    ``label`` False pastes the crop as an unlabelled occluder (it hides what it covers);
    ``edge_sigma`` > 0 blends its edges over that many pixels (defocus), its mask stays sharp.
    """

    crop: Crop
    centre: tuple[float, float]
    scale: float
    angle_deg: float
    gain: float = 1.0
    label: bool = True
    edge_sigma: float = 0.0


def _affine(crop: Crop, p: Placement) -> np.ndarray:
    """(2, 3) map from crop pixels to canvas pixels: rotate and scale about the crop centre."""
    import cv2

    h, w = crop.mask.shape
    M = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), p.angle_deg, p.scale)
    M[:, 2] += np.array(p.centre) - np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    return M


def _window(M: np.ndarray, shape: tuple[int, int], w: int, h: int) -> tuple[int, int, int, int] | None:
    """Canvas rectangle (x0, y0, x1, y1), exclusive ends, covering the warped crop; None if outside."""
    ch, cw = shape
    corners = np.array([[-1, -1, 1], [cw, -1, 1], [-1, ch, 1], [cw, ch, 1]], np.float64) @ M.T
    x0, y0 = np.floor(corners.min(0)).astype(int)
    x1, y1 = np.ceil(corners.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    return (int(x0), int(y0), int(x1), int(y1)) if x1 > x0 and y1 > y0 else None


def compose(background: np.ndarray, placements: Sequence[Placement], *, min_visible: float = 0.25,
            min_pixels: int = 20) -> Sample:
    """Paste crops onto ``background`` in order; later ones occlude earlier ones.

    Each crop's RGB is warped bilinearly and its mask by nearest neighbour; the
    warped mask's pixels are copied, so an instance's mask is exactly the pixels
    pasted for it and still visible.

    Args:
        background: (H, W, 3) uint8 canvas (not modified).
        placements: crops with their pose on the canvas.
        min_visible: instances with less than this fraction of their pasted pixels
            still visible are dropped from the labels (their pixels stay).
        min_pixels: instances with fewer visible pixels are dropped likewise.
    """
    import cv2

    canvas = np.array(background, dtype=np.uint8, copy=True)
    h, w = canvas.shape[:2]
    ids = np.full((h, w), -1, np.int16)
    pasted, obj_ids = [], []
    for p in placements:
        M = _affine(p.crop, p)
        window = _window(M, p.crop.mask.shape, w, h)
        if window is None:
            continue
        x0, y0, x1, y1 = window
        M[:, 2] -= (x0, y0)  # warp into the window only
        size = (x1 - x0, y1 - y0)
        mask = cv2.warpAffine(p.crop.mask.astype(np.uint8), M, size, flags=cv2.INTER_NEAREST,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
        n = int(mask.sum())
        if n == 0:
            continue
        rgb = cv2.warpAffine(p.crop.rgb, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if p.gain != 1.0:
            rgb = np.clip(rgb.astype(np.float32) * p.gain, 0, 255).astype(np.uint8)
        if p.edge_sigma > 0:  # a soft edge: the crop fades into what is behind it
            alpha = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), p.edge_sigma)[..., None]
            region = canvas[y0:y1, x0:x1].astype(np.float32)
            canvas[y0:y1, x0:x1] = np.clip(alpha * rgb + (1.0 - alpha) * region + 0.5, 0, 255).astype(np.uint8)
        else:
            canvas[y0:y1, x0:x1][mask] = rgb[mask]
        if not p.label:
            ids[y0:y1, x0:x1][mask] = -1
            continue
        ids[y0:y1, x0:x1][mask] = len(pasted)
        pasted.append(n)
        obj_ids.append(p.crop.obj_id)
    visible = np.bincount(ids[ids >= 0].ravel(), minlength=len(pasted)) if pasted else np.zeros(0, int)
    keep = [i for i, n in enumerate(pasted) if visible[i] >= max(min_pixels, min_visible * n)]
    remap = np.full(len(pasted) + 1, -1, np.int16)  # index -1 maps through the last slot
    remap[keep] = np.arange(len(keep), dtype=np.int16)
    ids = remap[ids]
    return Sample(canvas, ids, np.array([obj_ids[i] for i in keep], dtype=np.int64))


# -- backgrounds -------------------------------------------------------------------

def _value_noise(rng: np.random.Generator, w: int, h: int, cells: int) -> np.ndarray:
    import cv2

    grid = rng.random((cells + 1, int(cells * h / w) + 2, 3)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


def _checkerboard(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    import cv2

    cell = rng.uniform(4, 30)
    v, u = np.mgrid[0: 2 * height, 0: 2 * width].astype(np.float32)
    board = ((np.floor(u / cell) + np.floor(v / cell)) % 2)[..., None]
    a, b = rng.uniform(0, 255, 3), rng.uniform(0, 255, 3)
    img = (a * board + b * (1 - board)).astype(np.uint8)
    src = np.float32([[0, 0], [2 * width, 0], [2 * width, 2 * height], [0, 2 * height]])
    squeeze = rng.uniform(0, 0.45) * width
    dst = np.float32([[squeeze, 0], [width - squeeze, 0], [width, height], [0, height]])
    dst += rng.normal(0, 0.05 * width, dst.shape).astype(np.float32)
    M = cv2.getPerspectiveTransform(src, dst)
    out = cv2.warpPerspective(img, M, (width, height), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REFLECT)
    shade = np.linspace(rng.uniform(0.5, 1.0), rng.uniform(0.7, 1.2), height, dtype=np.float32)[:, None, None]
    return np.clip(out * shade + rng.normal(0, 3, out.shape), 0, 255).astype(np.uint8)


def procedural_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random (height, width, 3) uint8 background: gradient or noise, shapes, grain."""
    import cv2

    kind = rng.integers(4)
    if kind == 3:  # a checkerboard (a table cloth, a tiled floor) seen in perspective
        return _checkerboard(rng, width, height)
    if kind == 0:  # linear gradient between two colours
        a, b = rng.random(3), rng.random(3)
        angle = rng.uniform(0, 2 * np.pi)
        v, u = np.mgrid[0:height, 0:width].astype(np.float32)
        t = (u * np.cos(angle) + v * np.sin(angle))
        t = (t - t.min()) / max(float(np.ptp(t)), 1.0)
        img = a[None, None] * (1 - t[..., None]) + b[None, None] * t[..., None]
    elif kind == 1:  # multi-octave value noise
        img = sum(_value_noise(rng, width, height, c) * wgt for c, wgt in ((3, 0.5), (9, 0.3), (27, 0.2)))
        img = img * rng.uniform(0.5, 1.0, 3) + rng.uniform(0, 0.4, 3)
    else:  # flat colour
        img = np.broadcast_to(rng.random(3), (height, width, 3))
    img = np.clip(np.asarray(img, np.float32) * 255, 0, 255).astype(np.uint8)
    img = np.ascontiguousarray(img)
    scale = min(width, height)
    for _ in range(int(rng.integers(0, 16))):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        shape = rng.integers(4)
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        size = int(rng.uniform(0.03, 0.3) * scale)
        if shape == 0:
            cv2.rectangle(img, (x, y), (x + size, y + int(size * rng.uniform(0.3, 2))), colour, -1)
        elif shape == 1:
            cv2.circle(img, (x, y), max(2, size // 2), colour, -1)
        elif shape == 2:
            end = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.line(img, (x, y), end, colour, int(rng.integers(1, 6)))
        else:
            pts = (rng.random((int(rng.integers(3, 7)), 2)) * size + (x, y)).astype(np.int32)
            cv2.fillPoly(img, [pts], colour)
    grain = rng.normal(0, rng.uniform(0, 8), img.shape)
    return np.clip(img + grain, 0, 255).astype(np.uint8)


def _random_window(img: np.ndarray, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random window of ``img`` with the target aspect ratio, resized to (height, width), maybe mirrored."""
    import cv2

    ih, iw = img.shape[:2]
    frac = rng.uniform(0.5, 1.0)
    cw = min(iw, ih * width / height) * frac
    ch = cw * height / width
    x0, y0 = rng.uniform(0, iw - cw), rng.uniform(0, ih - ch)
    win = img[int(y0): int(y0 + ch), int(x0): int(x0 + cw)]
    if rng.random() < 0.5:
        win = win[:, ::-1]
    return np.ascontiguousarray(cv2.resize(win, (width, height), interpolation=cv2.INTER_AREA))


class BackgroundSource:
    """Backgrounds, then unlabelled clutter pasted on them.

    Args:
        folder: background photos (e.g. COCO); random windows of them are used. Without a
            folder: ``scenes`` (images of the dataset's scenes with its objects removed,
            see :func:`inpaint_objects`) for ``scene_fraction`` of the images, procedural
            backgrounds (:func:`procedural_background`) for the rest.
        scenes: (h, w, 3) uint8 images without target objects.
        scene_fraction: share of backgrounds taken from ``scenes`` (when there are any).
        distractors: crops of non-target things; 0 to ``max_distractors`` are pasted
            (unlabelled) on each background, so that the network learns to ignore them.
    """

    def __init__(self, folder: str | Path | None = None, scenes: Sequence[np.ndarray] = (),
                 scene_fraction: float = 0.5, distractors: Sequence[Crop] = (), max_distractors: int = 6) -> None:
        self.files: list[Path] = []
        if folder:
            root = Path(folder)
            if not root.is_dir():
                raise TrainingError(f"{root}: backgrounds folder not found")
            self.files = sorted(p for p in root.rglob("*") if p.suffix.lower() in _IMAGE_EXTS)
            if not self.files:
                raise TrainingError(f"{root}: no images ({', '.join(sorted(_IMAGE_EXTS))}) for backgrounds")
        self.scenes = list(scenes)
        self.scene_fraction = scene_fraction
        self.distractors = list(distractors)
        self.max_distractors = max_distractors

    def _base(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        if self.files:
            import cv2

            path = self.files[int(rng.integers(len(self.files)))]
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise TrainingError(f"{path}: cannot decode background image; remove it from the folder")
            return _random_window(img[:, :, ::-1], rng, width, height)
        if self.scenes and rng.random() < self.scene_fraction:
            return _random_window(self.scenes[int(rng.integers(len(self.scenes)))], rng, width, height)
        return procedural_background(rng, width, height)

    def __call__(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        img = self._base(rng, width, height)
        if not self.distractors:
            return img
        n = int(rng.integers(0, self.max_distractors + 1))
        picks = [self.distractors[int(i)] for i in rng.integers(len(self.distractors), size=n)]
        clutter = [Placement(c, (float(rng.uniform(0, width)), float(rng.uniform(0, height))),
                             width / c.source_width * float(np.exp(rng.uniform(-0.4, 0.4))),
                             float(rng.uniform(0, 360)), float(rng.uniform(0.8, 1.2))) for c in picks]
        return compose(img, clutter).image


def inpaint_objects(rgb: np.ndarray, masks: Sequence[np.ndarray], size: tuple[int, int]) -> np.ndarray:
    """``rgb`` at ``size`` (width, height) with the masked objects painted over from their surround.

    Args:
        rgb: (H, W, 3) uint8 image of a scene.
        masks: (H, W) bool masks of the objects to remove (e.g. all GT visible masks).
        size: output (width, height).
    """
    import cv2

    small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    hole = np.zeros(small.shape[:2], np.uint8)
    for m in masks:
        hole |= cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
    hole = cv2.dilate(hole, np.ones((5, 5), np.uint8))
    return cv2.inpaint(np.ascontiguousarray(small), hole, 5, cv2.INPAINT_TELEA)


# -- the generator -------------------------------------------------------------------

class CutPasteGenerator:
    """Cut-and-paste images as a pure function of (seed, index).

    Args:
        crops: the object crops to paste (every object should have some).
        size: (width, height) of the images, the network input size.
        max_objects: most pastes per image (uniform in 1..max_objects).
        seed: base seed.
        backgrounds: the background source (procedural by default).
        scale_range: random scale relative to the crop's own scale (log-uniform).
    """

    def __init__(self, crops: Sequence[Crop], size: tuple[int, int], max_objects: int = 20, seed: int = 0,
                 backgrounds: BackgroundSource | None = None, scale_range: tuple[float, float] = (0.7, 1.4)) -> None:
        if not crops:
            raise TrainingError("cut-and-paste needs object crops, and none were found")
        self.crops = list(crops)
        self.size = (int(size[0]), int(size[1]))
        self.max_objects, self.seed = int(max_objects), int(seed)
        self.backgrounds = backgrounds or BackgroundSource()
        self.scale_range = scale_range
        by_obj: dict[int, list[int]] = {}
        for i, c in enumerate(self.crops):
            by_obj.setdefault(c.obj_id, []).append(i)
        self._by_obj = [np.array(v) for _, v in sorted(by_obj.items())]

    def placements(self, rng: np.random.Generator) -> list[Placement]:
        """Random placements: objects drawn evenly over object ids, then crops within each."""
        w, h = self.size
        n = int(rng.integers(1, self.max_objects + 1))
        lo, hi = np.log(self.scale_range[0]), np.log(self.scale_range[1])
        out = []
        for _ in range(n):
            group = self._by_obj[int(rng.integers(len(self._by_obj)))]
            crop = self.crops[int(group[rng.integers(len(group))])]
            scale = w / crop.source_width * math.exp(rng.uniform(lo, hi))
            out.append(Placement(crop, (float(rng.uniform(0, w)), float(rng.uniform(0, h))), scale,
                                 float(rng.uniform(0, 360)), float(rng.uniform(0.8, 1.2))))
        return out

    def randomise(self, placements: Sequence[Placement], randomiser: Randomiser,
                  rng: np.random.Generator) -> list[Placement]:
        """Each placement's crop relit and recoloured, its edges maybe soft, occluders pasted over it.

        Occluders are the background source's distractor crops (none without distractors),
        centred within half the object's size of its centre, each right after its object.
        """
        occluders = self.backgrounds.distractors
        w = self.size[0]
        out = []
        for p in placements:
            c = p.crop
            rgb = randomiser.crop(c.rgb, rng)
            out.append(replace(p, crop=Crop(c.obj_id, rgb, c.mask, c.source_width),
                               edge_sigma=randomiser.edge_sigma(rng)))
            count = randomiser.occluder_count(rng)
            if not occluders:
                continue
            half = 0.5 * p.scale * max(c.mask.shape)
            for _ in range(count):
                d = occluders[int(rng.integers(len(occluders)))]
                centre = (p.centre[0] + float(rng.uniform(-half, half)), p.centre[1] + float(rng.uniform(-half, half)))
                out.append(Placement(d, centre, w / d.source_width * float(np.exp(rng.uniform(-0.5, 0.2))),
                                     float(rng.uniform(0, 360)), float(rng.uniform(0.8, 1.2)), label=False,
                                     edge_sigma=randomiser.edge_sigma(rng)))
        return out

    def __call__(self, index: int, randomiser: Randomiser | None = None, epoch: int = 0) -> Sample:
        """Image ``index``; with ``randomiser``, its domain randomisation for ``epoch``.

        The layout (background, objects, poses) depends on ``index`` only, so an image's
        randomised versions differ in look, not in content, from epoch to epoch.
        """
        rng = np.random.default_rng([self.seed, int(index)])
        background = self.backgrounds(rng, *self.size)
        placements = self.placements(rng)
        if randomiser is None:
            return compose(background, placements)
        dr = np.random.default_rng([self.seed, int(index), 104651, int(epoch)])
        sample = compose(background, self.randomise(placements, randomiser, dr))
        return Sample(randomiser.image(sample.image, dr), sample.instance_map, sample.obj_ids)


# -- crop sources --------------------------------------------------------------------

def crops_from_split(split, obj_ids: Sequence[int], per_object: int, *, min_visib: float = 0.6,
                     min_pixels: int = 200, seed: int = 0, keys: Sequence[tuple[int, int]] | None = None) -> list[Crop]:
    """Cut object crops from a split's images with their visible masks.

    Instances at least ``min_visib`` visible and ``min_pixels`` large qualify; up to
    ``per_object`` of them per object are drawn at random (over ``keys``, default all
    images) and cut along their visible box.
    """
    rng = np.random.default_rng(seed)
    wanted = set(int(o) for o in obj_ids)
    candidates: dict[int, list[tuple[int, int, int, tuple[float, ...]]]] = {o: [] for o in wanted}
    for sid, im in keys if keys is not None else split.image_keys():
        for g in split.gt(sid, im):
            box = g.bbox_visib
            if g.obj_id in wanted and box is not None and g.visib_fract >= min_visib and box[2] * box[3] >= min_pixels:
                candidates[g.obj_id].append((sid, im, g.gt_index, box))
    chosen: dict[tuple[int, int], list[tuple[int, int, tuple[float, ...]]]] = {}
    for obj_id, cands in candidates.items():
        for j in rng.permutation(len(cands))[:per_object]:
            sid, im, gi, box = cands[j]
            chosen.setdefault((sid, im), []).append((obj_id, gi, box))
    crops = []
    for (sid, im), items in sorted(chosen.items()):
        rgb = split.frame(sid, im).rgb
        for obj_id, gi, (x, y, bw, bh) in items:
            mask = split.mask(sid, im, gi)
            win = (slice(int(y), int(y + bh)), slice(int(x), int(x + bw)))
            if mask[win].sum() < min_pixels / 2:
                continue
            crops.append(Crop(obj_id, np.ascontiguousarray(rgb[win]), np.ascontiguousarray(mask[win]), rgb.shape[1]))
    return crops


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array([
        [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
        [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
        [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
    ])


def render_crops(models, camera, obj_ids: Sequence[int], per_object: int, *,
                 distance_mm: tuple[float, float] | None = None, seed: int = 0, realistic: bool = True) -> list[Crop]:
    """Render each object alone at random orientations and cut it out.

    Args:
        models: {obj_id: ObjectModel}.
        camera: the dataset's camera (sets the crops' scale: source_width = camera.width).
        distance_mm: range of object distances; default 3 to 8 diameters of the largest object.
        seed: seeds the orientations, distances and lights.
        realistic: light each crop with :func:`posekit.synth.lighting.shade` (several coloured
            lights, highlights, self-shadows, ambient occlusion); False: one white Lambertian
            light, as the renderer shades.
    """
    from ..render import Light, Renderer, pixel_rays
    from ..synth.lighting import shade
    from ..types import Pose

    rng = np.random.default_rng(seed)
    lights_rng = np.random.default_rng([seed, 613])  # its own stream: poses do not depend on ``realistic``
    renderer = Renderer({o: models[o].mesh for o in obj_ids})
    if distance_mm is None:
        d = max(models[o].diameter for o in obj_ids)
        distance_mm = (3.0 * d, 8.0 * d)
    crops = []
    for obj_id in obj_ids:
        mesh = models[obj_id].mesh
        for _ in range(per_object):
            z = rng.uniform(*distance_mm)
            pose = Pose(_random_rotation(rng), np.array([0.0, 0.0, z]))
            r = models[obj_id].diameter / 2.0 * camera.fx / z + 2
            cx, cy = camera.cx, camera.cy
            roi = (int(cx - r), int(cy - r), int(cx + r) + 2, int(cy + r) + 2)
            light = Light(tuple(rng.normal(size=3) + (0, 0, 2)), float(rng.uniform(0.4, 0.9)))
            ambient = float(rng.uniform(0.2, 0.5))
            if realistic:  # the renderer gives the albedo (unlit, ambient 1); shade() lights it
                out = renderer.render(camera, [(obj_id, pose)], lights=(), ambient=1.0, roi=roi)
            else:
                out = renderer.render(camera, [(obj_id, pose)], lights=(light,), ambient=ambient, roi=roi)
            mask = out.instance == 0
            if mask.sum() < 20:
                continue
            ys, xs = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
            win = (slice(ys[0], ys[-1] + 1), slice(xs[0], xs[-1] + 1))
            rgb, m = np.array(out.rgb[win]), mask[win]
            if realistic:
                x0, y0 = int(xs[0]), int(ys[0])
                rays = pixel_rays(camera, (x0, y0, x0 + m.shape[1], y0 + m.shape[0]))[..., 3:][m]
                points = rays * out.depth[win][m][:, None]
                posed = (np.asarray(mesh.vertices, np.float64) @ pose.R.T + pose.t, mesh.faces)
                rgb[m] = shade(rgb[m].astype(np.float32) / 255.0, points.astype(np.float32), out.normals[win][m],
                               posed, lights_rng, 0.25 * models[obj_id].diameter)
            rgb[~m] = rgb[m].mean(axis=0)  # no black fringe where bilinear warping mixes in the surround
            crops.append(Crop(obj_id, rgb, np.ascontiguousarray(m), camera.width))
    return crops


def _box(size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sx, sy, sz = size / 2
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def _cylinder(radius: float, height: float, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(theta), radius * np.sin(theta)], 1)
    hz = height / 2
    v = np.concatenate([np.c_[ring, np.full(n, -hz)], np.c_[ring, np.full(n, hz)], [[0, 0, -hz], [0, 0, hz]]])
    i, j = np.arange(n), (np.arange(n) + 1) % n
    f = np.concatenate([np.c_[i, j, i + n], np.c_[j, j + n, i + n],
                        np.c_[np.full(n, 2 * n), j, i], np.c_[np.full(n, 2 * n + 1), i + n, j + n]])
    return v, f


def _sphere(radius: float, n: int = 24, rings: int = 11) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
    phi = np.linspace(0, np.pi, rings + 2)[1:-1]
    ring_pts = [np.c_[radius * np.sin(p) * np.cos(theta), radius * np.sin(p) * np.sin(theta),
                      np.full(n, radius * np.cos(p))] for p in phi]
    v = np.concatenate(ring_pts + [[[0, 0, radius], [0, 0, -radius]]])
    i, j = np.arange(n), (np.arange(n) + 1) % n
    bands = [np.c_[a * n + i, a * n + j, (a + 1) * n + i] for a in range(rings - 1)]
    bands += [np.c_[a * n + j, (a + 1) * n + j, (a + 1) * n + i] for a in range(rings - 1)]
    caps = [np.c_[np.full(n, rings * n), j, i], np.c_[np.full(n, rings * n + 1), (rings - 1) * n + i, (rings - 1) * n + j]]
    return v, np.concatenate(bands + caps)


def primitive_meshes(rng: np.random.Generator, count: int, scale_mm: float):
    """``count`` random boxes, cylinders and spheres (about ``scale_mm`` across) in random colours.

    Returns:
        {-k: ObjectModel} with negative ids (they are never targets), for :func:`render_crops`.
    """
    from ..types import Mesh, ObjectModel

    out = {}
    for k in range(1, count + 1):
        size = rng.uniform(0.4, 1.5, 3) * scale_mm
        kind = rng.integers(3)
        v, f = _box(size) if kind == 0 else _cylinder(size[0] / 2, size[2]) if kind == 1 else _sphere(size[0] / 2)
        shade = rng.uniform(0.75, 1.0, (len(v), 1))
        colours = np.clip(rng.uniform(20, 235, 3) * shade, 0, 255).astype(np.uint8)
        mesh = Mesh(v.astype(np.float32), f.astype(np.int32), vertex_colors=colours)
        out[-k] = ObjectModel(-k, mesh, float(np.linalg.norm(v.max(0) - v.min(0))))
    return out


def clutter_meshes(rng: np.random.Generator, count: int, ycb_fraction: float = 0.6):
    """``count`` everyday-looking non-targets: the synthetic scenes' distractors
    (:func:`posekit.synth.scene.make_distractor`), YCB scans in random two-colour patterns and
    textured boxes, labelled cans, balls and cones, at their own sizes (mm).

    Returns:
        {-k: ObjectModel} with negative ids, as :func:`primitive_meshes`.
    """
    from ..synth.scene import make_distractor
    from ..types import ObjectModel

    out = {}
    for k in range(1, count + 1):
        mesh = make_distractor(rng, ycb_fraction)
        v = mesh.vertices
        out[-k] = ObjectModel(-k, mesh, float(np.linalg.norm(v.max(0) - v.min(0))))
    return out
