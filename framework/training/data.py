"""The training and validation images of a detector: cut-and-paste, optionally with train_pbr.

:class:`TrainingData` lists items (``("cutpaste", index)`` or ``("pbr", (scene_id,
im_id))``), fixed by the seed: the last ``val_fraction`` of the cut-and-paste
indices and a seeded ``val_fraction`` of the train_pbr images are validation.
Training items get the domain randomisation of :mod:`~posekit.training.augment`
(new for every epoch) and the online augmentation (a horizontal flip or a colour
variation) with probability ``aug_prob``; validation items never do.
"""
from __future__ import annotations

import hashlib
import json
import math
import pickle
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import TrainingError
from ..fileio import atomic_write, cache_root
from .augment import Randomisation, Randomiser
from .cutpaste import (
    BackgroundSource,
    Crop,
    CutPasteGenerator,
    Sample,
    clutter_meshes,
    crops_from_split,
    inpaint_objects,
    primitive_meshes,
    render_crops,
)

__all__ = ["TrainingData", "augment", "load_pbr_sample", "collect_crops", "make_backgrounds", "is_gray_dataset",
           "preview"]

Item = tuple[str, object]
#: train_pbr samples are kept in memory (at the input size) up to this many bytes.
_PBR_CACHE_BYTES = 1 << 30


def is_gray_dataset(dataset) -> bool:
    """True when the dataset's images are gray (a ``gray/`` image folder, as ITODD)."""
    for name in dataset.splits:
        for scene in sorted(dataset.root.joinpath(name).iterdir()):
            if scene.is_dir():
                return (scene / "gray").is_dir() and not (scene / "rgb").is_dir()
    return False


def load_pbr_sample(split, key: tuple[int, int], size: tuple[int, int], min_pixels: int = 20,
                    obj_ids: Sequence[int] | None = None) -> Sample:
    """One train_pbr image at ``size`` (width, height) with its GT visible masks (of ``obj_ids`` only, if
    given: the other objects are background)."""
    import cv2

    w, h = size
    keep = None if obj_ids is None else {int(o) for o in obj_ids}
    rgb = cv2.resize(split.frame(*key).rgb, (w, h), interpolation=cv2.INTER_AREA)
    ids = np.full((h, w), -1, np.int16)
    found = []
    for g in split.gt(*key):
        if g.visib_fract == 0.0 or (keep is not None and g.obj_id not in keep):
            continue
        mask = cv2.resize(split.mask(*key, g.gt_index).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        mask &= ids < 0
        if mask.sum() >= min_pixels:
            ids[mask] = len(found)
            found.append(g.obj_id)
    return Sample(rgb, ids, np.array(found, dtype=np.int64))


def _jitter_colour(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation, hue and noise variation of an RGB uint8 image."""
    import cv2

    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-10, 10)) % 180
    hsv[..., 1] *= rng.uniform(0.7, 1.3)
    img = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    mean = img.mean()
    img = (img - mean) * rng.uniform(0.7, 1.3) + mean * rng.uniform(0.7, 1.3)
    img += rng.normal(0, rng.uniform(0, 6), img.shape)
    if rng.random() < 0.3:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.2))
    return np.clip(img, 0, 255).astype(np.uint8)


def augment(sample: Sample, rng: np.random.Generator, prob: float) -> Sample:
    """With probability ``prob``: a horizontal flip (image and masks) or a colour variation, half each."""
    if rng.random() >= prob:
        return sample
    if rng.random() < 0.5:
        return Sample(np.ascontiguousarray(sample.image[:, ::-1]), np.ascontiguousarray(sample.instance_map[:, ::-1]),
                      sample.obj_ids)
    return Sample(_jitter_colour(sample.image, rng), sample.instance_map, sample.obj_ids)


def _gt_distances(dataset) -> tuple[float, float] | None:
    """Range (5th-95th percentile) of GT object distances in mm over the dataset's splits, if any."""
    z = []
    for name in dataset.splits:
        split = dataset.split(name)
        for key in split.image_keys()[:200]:
            z += [g.pose.t[2] for g in split.gt(*key)]
    if not z:
        return None
    return float(np.percentile(z, 5)), float(np.percentile(z, 95))


def collect_crops(dataset, obj_ids: Sequence[int], source: str, per_object: int, seed: int,
                  shaded: bool = True) -> list[Crop]:
    """Object crops for cut-and-paste.

    ``auto``: crops from train_pbr when the dataset has it, plus ``per_object / 2``
    renders of the models for each object that got fewer than half of ``per_object``
    (``per_object`` renders each without train_pbr); ``train_pbr`` or ``val``: crops
    from that split only; ``render``: ``per_object`` renders per object. ``shaded``: renders
    lit by :func:`~posekit.training.cutpaste.shade` (else one white Lambertian light).
    """
    crops: list[Crop] = []
    cut = False
    if source in ("auto", "train_pbr", "val"):
        name = "val" if source == "val" else "train_pbr"
        if dataset.has_split(name):
            crops, cut = crops_from_split(dataset.split(name), obj_ids, per_object, seed=seed), True
        elif source != "auto":
            raise TrainingError(f"{dataset.root}: no {name} split to cut object crops from; "
                                "use --crops render or --crops auto")
    if source in ("auto", "render"):
        counts = {o: sum(c.obj_id == o for c in crops) for o in obj_ids}
        need = [o for o in obj_ids if counts[o] < per_object / 2 or not cut]
        if need:
            camera = _camera(dataset)
            n = max(per_object // 2, 1) if cut else per_object
            crops += render_crops(dataset.models(), camera, need, n, distance_mm=_gt_distances(dataset), seed=seed,
                                  realistic=shaded)
    missing = sorted(set(obj_ids) - {c.obj_id for c in crops})
    if missing:
        raise TrainingError(f"{dataset.root}: no usable crops of objects {missing} (source {source!r})")
    return crops


def make_backgrounds(dataset, config, obj_ids: Sequence[int]) -> BackgroundSource:
    """The background source of a run: a user's folder, else inpainted train_pbr scenes and
    procedural images; with rendered primitives (or clutter, ``distractor_kind``) as distractors."""
    scenes = []
    if not config.backgrounds and config.scene_backgrounds and dataset.has_split("train_pbr"):
        split = dataset.split("train_pbr")
        keys = split.image_keys()
        pick = np.random.default_rng([config.seed, 31]).permutation(len(keys))[: config.scene_backgrounds]
        for i in sorted(pick):
            key = keys[int(i)]
            masks = [split.mask(*key, g.gt_index) for g in split.gt(*key) if g.visib_fract != 0.0]
            scenes.append(inpaint_objects(split.frame(*key).rgb, masks, config.input_size))
    distractors: list[Crop] = []
    if config.distractors:
        models = dataset.models()
        scale = float(np.median([models[o].diameter for o in obj_ids]))
        rng = np.random.default_rng([config.seed, 37])
        prims = (clutter_meshes(rng, config.distractors) if config.distractor_kind == "clutter"
                 else primitive_meshes(rng, config.distractors, scale))
        distractors = render_crops(prims, _camera(dataset), list(prims), 1,
                                   distance_mm=_gt_distances(dataset), seed=config.seed + 1,
                                   realistic=config.shaded_crops)
    return _background_source(config, scenes, distractors)


def _background_source(config, scenes, distractors) -> BackgroundSource:
    """The run's BackgroundSource over made (or cached) scenes and distractor crops."""
    return BackgroundSource(config.backgrounds or None, scenes=scenes, scene_fraction=config.scene_fraction,
                            distractors=distractors, max_distractors=config.distractors_per_image)


#: Bump when collect_crops, make_backgrounds or what they call change their output.
_INPUTS_VERSION = 1


def cached_inputs(dataset, config, obj_ids: Sequence[int]) -> tuple[list[Crop], BackgroundSource]:
    """:func:`collect_crops` and :func:`make_backgrounds`, from a cache when one was made.

    The two take seconds (shaded renders of the models, inpainted scenes) and give the
    same result for every detector trained on a dataset with the same settings, and for a
    resumed run; the selection trains several. The cache (``training/`` in
    :func:`~posekit.fileio.cache_root`) is keyed by those settings and by the size and
    time of every file of the dataset's models and of its train_pbr and val annotations,
    so a regenerated dataset is never served stale crops.
    """
    from .. import __version__

    root = Path(dataset.root)
    stamp = []
    for sub, pattern in ((dataset.models_folder, "*"), ("train_pbr", "*/scene_*.json"), ("val", "*/scene_*.json")):
        for f in sorted(p for p in (root / sub).glob(pattern) if p.is_file()):
            st = f.stat()
            stamp.append([str(f.relative_to(root)), st.st_size, st.st_mtime_ns])
    fields = {k: getattr(config, k) for k in ("crops", "crops_per_object", "seed", "shaded_crops", "input_size",
                                              "scene_backgrounds", "scene_fraction", "distractors", "backgrounds")}
    if config.distractor_kind != "primitives":  # keys of runs from before the option stay as they were
        fields["distractor_kind"] = config.distractor_kind
    key = json.dumps([str(root.resolve()), [int(o) for o in obj_ids], fields, stamp, _INPUTS_VERSION, __version__],
                     sort_keys=True, default=str)
    path = cache_root() / "training" / f"inputs-{hashlib.sha1(key.encode()).hexdigest()[:16]}.pkl"
    if path.is_file():
        try:
            with open(path, "rb") as fh:
                crops, scenes, distractors = pickle.load(fh)
            return crops, _background_source(config, scenes, distractors)
        except Exception:  # a truncated or foreign file: make it again
            path.unlink(missing_ok=True)
    crops = collect_crops(dataset, obj_ids, config.crops, config.crops_per_object, config.seed, config.shaded_crops)
    backgrounds = make_backgrounds(dataset, config, obj_ids)
    try:
        atomic_write(path, lambda fh: pickle.dump((crops, backgrounds.scenes, backgrounds.distractors), fh,
                                                  protocol=pickle.HIGHEST_PROTOCOL), binary=True)
    except OSError:  # a read-only cache folder: train without it
        pass
    return crops, backgrounds


def _camera(dataset):
    if dataset.default_camera is not None:
        return dataset.default_camera
    for name in dataset.splits:
        split = dataset.split(name)
        keys = split.image_keys()
        if keys:
            return split.camera(*keys[0])[0]
    raise TrainingError(f"{dataset.root}: no camera (camera.json or any split) to render crops with")


def _pbr_repeats(keys: Sequence[tuple[int, int]], n_cutpaste: int, share: float) -> list[Item]:
    """train_pbr training items: each key once, then repeats ``(scene, im, k)`` until they make ``share``.

    A quick dataset has a few dozen train_pbr images against hundreds of cut-and-paste ones;
    repeating them (each repeat with its own randomisation) gives them the weight ``share``.
    """
    items: list[Item] = [("pbr", k) for k in keys]
    if not keys or share <= 0:
        return items
    want = math.ceil(share * n_cutpaste / (1.0 - share))
    for j in range(max(want - len(keys), 0)):
        sid, im = keys[j % len(keys)]
        items.append(("pbr", (sid, im, 1 + j // len(keys))))
    return items


@dataclass
class _Split:
    train: list[Item]
    val: list[Item]


class TrainingData:
    """Items of one training run and the samples they stand for.

    Args:
        dataset: the BopDataset.
        config: the TrainConfig.
        obj_ids: the dataset's object ids (class k + 1 is obj_ids[k]).
    """

    def __init__(self, dataset, config, obj_ids: Sequence[int]) -> None:
        self.dataset, self.config = dataset, config
        self.obj_ids = [int(o) for o in obj_ids]
        self.size = config.input_size
        crops, backgrounds = cached_inputs(dataset, config, self.obj_ids)
        self.n_crops = len(crops)
        self.generator = CutPasteGenerator(crops, self.size, config.max_objects, config.seed, backgrounds,
                                           scale_range=(config.paste_scale_min, config.paste_scale_max))
        dr = Randomisation.from_config(config)
        self.randomiser = Randomiser(dr) if dr.per_object or dr.per_image else None
        n_val = max(1, int(round(config.images * config.val_fraction)))
        n_train = config.images - n_val
        split = _Split([("cutpaste", i) for i in range(n_train)],
                       [("cutpaste", n_train + i) for i in range(n_val)])
        self.pbr = None
        if config.trainset == "cutpaste+pbr":
            if not dataset.has_split("train_pbr"):
                raise TrainingError(f"{dataset.root}: training set cutpaste+pbr needs a train_pbr split; "
                                    "use --trainset cutpaste")
            self.pbr = dataset.split("train_pbr")
            keys = self.pbr.image_keys()
            order = np.random.default_rng(config.seed).permutation(len(keys))
            if config.pbr_images:
                order = order[: config.pbr_images]
            n_pbr_val = max(1, int(round(len(order) * config.val_fraction)))
            split.val += [("pbr", keys[i]) for i in order[:n_pbr_val]]
            split.train += _pbr_repeats([keys[i] for i in order[n_pbr_val:]], n_train, config.pbr_share)
        self.train_items, self.val_items = split.train, split.val
        self._pbr_cache: dict[tuple[int, int], Sample] = {}
        self._pbr_cache_bytes = 0

    def sample(self, item: Item) -> Sample:
        kind, key = item
        if kind == "cutpaste":
            return self.generator(int(key))
        key = tuple(key)[:2]  # a repeat (scene, im, k) is the same image
        if key in self._pbr_cache:
            return self._pbr_cache[key]
        sample = load_pbr_sample(self.pbr, key, self.size, obj_ids=self.obj_ids)
        size = sample.image.nbytes + sample.instance_map.nbytes
        if self._pbr_cache_bytes + size <= _PBR_CACHE_BYTES:
            self._pbr_cache[key] = sample
            self._pbr_cache_bytes += size
        return sample

    def training_sample(self, item: Item, epoch: int) -> Sample:
        """The item's sample with this epoch's domain randomisation and online augmentation."""
        kind, key = item
        salt = (1 << 40) + key[0] * 1_000_003 + key[1] if kind == "pbr" else int(key)
        repeat = [key[2]] if kind == "pbr" and len(key) > 2 else []
        rng = np.random.default_rng([self.config.seed, 7919, epoch, salt, *repeat])
        if self.randomiser is None:
            sample = self.sample(item)
        elif kind == "cutpaste":
            sample = self.generator(int(key), self.randomiser, epoch)
        else:  # a train_pbr render: only the camera effects
            base = self.sample(item)
            sample = Sample(self.randomiser.image(base.image, rng), base.instance_map, base.obj_ids)
        return augment(sample, rng, self.config.aug_prob)


def preview(dataset, config, count: int = 12, cols: int = 4) -> np.ndarray:
    """A picture of ``count`` training images as the network sees them, for judging a setting's look.

    The images are spread over the run's training list (cut-and-paste images, and train_pbr
    renders with ``cutpaste+pbr``), each with its first epoch's randomisation and
    augmentation, at the network's input size. Each labelled instance is outlined in its
    object's colour with its obj_id; what has no outline (distractors, background) is
    unlabelled. Each tile is captioned with its source.
    """
    from ..viz import outline_masks, palette, tile

    if count < 1:
        raise TrainingError(f"preview: count must be at least 1, got {count}")
    obj_ids = config.object_ids(dataset.obj_ids)
    data = TrainingData(dataset, config, obj_ids)
    colours = dict(zip(obj_ids, palette(len(obj_ids))))
    picks = np.unique(np.linspace(0, len(data.train_items) - 1, min(count, len(data.train_items))).astype(int))
    images, captions = [], []
    for i in picks:
        item = data.train_items[int(i)]
        sample = data.training_sample(item, 0)
        ids = [int(o) for o in sample.obj_ids]
        images.append(outline_masks(sample.image, sample.masks, [str(o) for o in ids],
                                    [colours.get(o, (255, 255, 255)) for o in ids]))
        kind, key = item
        captions.append(f"cut-and-paste {key}" if kind == "cutpaste" else f"train_pbr {key[0]}/{key[1]}")
    return tile(images, cols, captions)
