"""Reader of the BOP dataset format (https://bop.felk.cvut.cz/datasets/).

Layout::

    DATASET/
      camera*.json                     optional: default intrinsics and image size
      test_targets_bop19.json          the test targets of the BOP 19+ protocol
      models/models_info.json          diameter, extents, symmetries per object
      models/obj_000001.ply            meshes in mm (textures alongside)
      models/models_symmetries_geometric.json   posekit: shape-only symmetries (optional)
      models_eval/                     meshes used by the evaluation (optional)
      (T-LESS ships models_cad/ and models_reconst/ instead of models/: see find_models_folder)
      SPLIT/000001/                    one folder per scene, for SPLIT in train_pbr, val, test, ...
        rgb/000000.png|jpg  (gray/ for ITODD)
        depth/000000.png    uint16, times depth_scale = mm
        mask/000000_000000.png, mask_visib/000000_000000.png   (image_gt-index)
        scene_camera.json, scene_gt.json, scene_gt_info.json

Everything loads lazily: a frame reads its images when asked for, a scene its
JSON files when first touched; models load once. Real datasets are read as a
BOP user expects: rotations orthonormal only to ~1e-3 are accepted, jpg and png
mix, nearly invisible objects are kept.
"""
from __future__ import annotations

import functools
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError
from ..fileio import load_json
from ..types import CameraIntrinsics, Frame, Mesh, ObjectModel, Pose
from .symmetry import BOP_EVAL_STEP, symmetry_transforms

__all__ = ["GEOMETRIC_SYMMETRIES_FILE", "BopDataset", "BopSplit", "GtInstance", "Target", "find_models_folder",
           "is_models_folder", "load_json", "models_folder_of"]

GEOMETRIC_SYMMETRIES_FILE = "models_symmetries_geometric.json"
#: BOP-style step parameter for continuous geometric symmetries: ceil(pi / step)
#: rotations 2 pi / n apart, i.e. 72 rotations 5 degrees apart (for the featurepoint verifier).
GEOMETRIC_STEP = np.radians(2.5)
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def is_models_folder(path: Path) -> bool:
    """Whether ``path`` is a folder of object models (it holds models_info.json or obj_*.ply meshes)."""
    return path.is_dir() and ((path / "models_info.json").is_file() or any(path.glob("obj_*.ply")))


def models_folder_of(path: Path) -> Path:
    """A models folder given itself (or a folder without models folders), else ``path``'s own
    (:func:`find_models_folder`): what ``--models DIR`` means, a models folder or a dataset root."""
    if is_models_folder(path) or not any(path.glob("models*")):
        return path
    return path / find_models_folder(path)


def find_models_folder(root: Path) -> str:
    """The name of the folder of ``root`` whose meshes are the dataset's models.

    ``models/`` when it exists. Otherwise the one ``models_*/`` folder besides
    ``models_eval/`` that holds meshes or a models_info.json; of several,
    ``models_cad/``, as bop_toolkit chooses for T-LESS (which ships
    ``models_cad/``, ``models_reconst/`` and ``models_eval/``, no ``models/``).

    Raises:
        DatasetError: no such folder, or several with none preferred (naming them and
            how to choose one).
    """
    if (root / "models").is_dir():
        return "models"
    found = sorted(p.name for p in root.glob("models_*") if p.name != "models_eval" and is_models_folder(p))
    if len(found) == 1:
        return found[0]
    if "models_cad" in found:
        return "models_cad"
    if not found:
        raise DatasetError(f"{root}: not a BOP dataset (no models/ folder, nor models_cad/ or another models_*/ "
                           "with meshes); see the README on BOP datasets")
    raise DatasetError(f"{root}: no models/ folder, and {len(found)} candidates ({', '.join(f + '/' for f in found)}); "
                       f"choose one by linking it as models/ (e.g. `ln -s {found[0]} {root / 'models'}`)")


def _int_keyed(path: Path, raw: Any, what: str) -> dict[int, Any]:
    """A JSON object keyed by integer ids (``{"0": ...}``) as {int: value}; DatasetError naming the file."""
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: must map {what} ids to entries (a JSON object), got {type(raw).__name__}")
    out = {}
    for k, v in raw.items():
        try:
            out[int(k)] = v
        except ValueError:
            raise DatasetError(f"{path}: key {k!r} is not an integer {what} id") from None
    return out


def _at_entry(path: Path, im_id: int) -> str:
    """``"PATH, line N"`` of image ``im_id``'s entry (its ``"im_id":`` key) in an image-keyed JSON file.

    Only for error messages: the file is scanned again; just ``PATH`` when the
    key is not found (e.g. the whole file on one line).
    """
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return str(path)
    key = re.compile(rf'^\s*[{{,]?\s*"{int(im_id)}"\s*:')
    for number, line in enumerate(lines, start=1):
        if key.match(line):
            return f"{path}, line {number}"
    return str(path)


#: What a malformed but well-formed JSON entry raises when read (wrong types, missing keys).
_ENTRY_ERRORS = (KeyError, ValueError, TypeError, AttributeError, IndexError)


class _FormatError(DatasetError):
    """An image's camera or depth in a form posekit cannot use (a bad cam_K, 8-bit depth), as opposed to
    a file that is missing or unreadable: when no checked image escapes it, the run is refused up front."""


def _read_image(path: Path, flags: int) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise DatasetError(f"{path}: image not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DatasetError(f"{path}: cannot decode image (corrupt or unsupported)")
    return img


@dataclass(frozen=True)
class GroundTruthCheck:
    """What :meth:`BopSplit.check_depth_scale` measured on a split's ground truth.

    Attributes:
        images: the images compared ("scene/image, ...").
        depth_ratio: median depth at the objects' projected mesh points over their distance (about 1;
            None with under 50 such points); points: how many.
        box_size, box_offset: median size ratio and centre offset of the projected meshes against
            scene_gt_info.json's ``bbox_obj`` (None with fewer than 3 boxes); boxes: how many.
    """

    images: str
    depth_ratio: float | None
    points: int
    box_size: float | None
    box_offset: float | None
    boxes: int


@dataclass(frozen=True)
class GtInstance:
    """One ground-truth object instance of an image.

    Attributes:
        obj_id: object id.
        pose: object-to-camera pose (mm).
        gt_index: its index in scene_gt.json's list for the image (names its masks).
        visib_fract: visible fraction from scene_gt_info.json (-1 when unknown).
        bbox_visib: visible box (x, y, w, h) in pixels, or None.
    """

    obj_id: int
    pose: Pose
    gt_index: int
    visib_fract: float = -1.0
    bbox_visib: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class Target:
    """A BOP 19 test target: ``inst_count`` instances of ``obj_id`` in one image."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


class _Scene:
    """One scene folder; its JSON files are read on first use."""

    def __init__(self, split: BopSplit, scene_id: int, path: Path) -> None:
        self.split, self.scene_id, self.path = split, scene_id, path

    @functools.cached_property
    def camera_json(self) -> dict[int, dict[str, Any]]:
        path = self.path / "scene_camera.json"
        return _int_keyed(path, load_json(path), "image")

    @functools.cached_property
    def gt_json(self) -> dict[int, list[dict[str, Any]]]:
        path = self.path / "scene_gt.json"
        if not path.exists():
            return {}
        return _int_keyed(path, load_json(path), "image")

    @functools.cached_property
    def gt_info_json(self) -> dict[int, list[dict[str, Any]]]:
        path = self.path / "scene_gt_info.json"
        if not path.exists():
            return {}
        return _int_keyed(path, load_json(path), "image")

    @functools.cached_property
    def image_folder(self) -> str:
        for name in ("rgb", "gray"):
            if (self.path / name).is_dir():
                return name
        raise DatasetError(f"{self.path}: no rgb/ or gray/ image folder")

    def image_path(self, folder: str, im_id: int) -> Path:
        base = self.path / folder / f"{im_id:06d}"
        for ext in _IMAGE_EXTS:
            candidate = base.with_suffix(ext)
            if candidate.exists():
                return candidate
        raise DatasetError(f"{base}.png: image not found (also tried {', '.join(_IMAGE_EXTS[1:])})")


class BopSplit:
    """One split (``test``, ``val``, ``train_pbr``, ...) of a BOP dataset."""

    def __init__(self, dataset: BopDataset, name: str, path: Path) -> None:
        self.dataset, self.name, self.path = dataset, name, path
        scenes = {}
        for child in sorted(path.iterdir()):
            if child.is_dir() and child.name.isdigit():
                scenes[int(child.name)] = _Scene(self, int(child.name), child)
        if not scenes:
            raise DatasetError(f"{path}: split has no scene folders (expected e.g. {path / '000001'})")
        self._scenes = scenes
        self._size_cache: dict[int, tuple[int, int]] = {}
        self._target_counts: dict[tuple[int, int], dict[int, int]] | None = None
        self._depth_checked = False  # check_depth_scale ran
        self._depth_report: GroundTruthCheck | None = None

    def __repr__(self) -> str:
        return f"BopSplit({self.dataset.name!r}, {self.name!r}, {len(self._scenes)} scenes)"

    @property
    def scene_ids(self) -> list[int]:
        return list(self._scenes)

    def _scene(self, scene_id: int) -> _Scene:
        try:
            return self._scenes[int(scene_id)]
        except KeyError:
            raise DatasetError(f"{self.path}: no scene {scene_id}") from None

    # -- images --------------------------------------------------------------
    def image_keys(self) -> list[tuple[int, int]]:
        """All (scene_id, im_id) of the split in file order (scene, then image)."""
        keys = []
        for sid, scene in self._scenes.items():
            keys += [(sid, im) for im in sorted(scene.camera_json)]
        return keys

    def targets(self) -> list[Target]:
        """Targets: test_targets_bop19.json for test splits when present, else from the GT."""
        path = self.dataset.root / "test_targets_bop19.json"
        if self.name.startswith("test") and path.exists():
            raw = load_json(path)
            try:
                out = [Target(int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"]), int(t["inst_count"]))
                       for t in raw]
            except (KeyError, TypeError, ValueError) as exc:
                raise DatasetError(f"{path}: each target needs scene_id, im_id, obj_id, inst_count ({exc})") from None
            bad = next((t for t in out if t.inst_count < 1), None)
            if bad is not None:
                raise DatasetError(f"{path}: target scene {bad.scene_id} image {bad.im_id} object {bad.obj_id} has "
                                   f"inst_count {bad.inst_count}; it must be at least 1 (an object not in the image "
                                   "is no target)")
            return out
        out = []
        for sid, im in self.image_keys():
            out += [Target(sid, im, obj, n) for obj, n in sorted(self._gt_counts(sid, im).items())]
        return out

    def _gt_counts(self, scene_id: int, im_id: int) -> dict[int, int]:
        """obj_id -> number of ground-truth instances in the image (its scene's scene_gt.json)."""
        scene = self._scene(scene_id)
        counts: dict[int, int] = {}
        try:
            for inst in scene.gt_json.get(int(im_id), []):
                counts[int(inst["obj_id"])] = counts.get(int(inst["obj_id"]), 0) + 1
        except _ENTRY_ERRORS as exc:
            where = _at_entry(scene.path / "scene_gt.json", im_id)
            raise DatasetError(f"{where}: image {im_id}: each instance needs an integer obj_id ({exc!r})") from None
        return counts

    def instance_counts(self, scene_id: int, im_id: int) -> dict[int, int]:
        """The image's targets as obj_id -> inst_count (:meth:`targets`; empty when it has none).

        A test split with test_targets_bop19.json reads that file once; any other
        split counts the image's ground-truth instances (its scene's scene_gt.json only).
        """
        path = self.dataset.root / "test_targets_bop19.json"
        if self.name.startswith("test") and path.exists():
            if self._target_counts is None:
                counts: dict[tuple[int, int], dict[int, int]] = {}
                for t in self.targets():
                    per = counts.setdefault((t.scene_id, t.im_id), {})
                    per[t.obj_id] = per.get(t.obj_id, 0) + t.inst_count
                self._target_counts = counts
            return dict(self._target_counts.get((int(scene_id), int(im_id)), {}))
        return self._gt_counts(scene_id, im_id)

    def target_keys(self) -> list[tuple[int, int]]:
        """The images that have targets, in file order (scene, then image).

        Every target image is there, also one that its scene_camera.json lacks (or
        whose scene folder is missing): reading it fails with a DatasetError that
        says so, and a run reports it as skipped instead of never seeing it.
        """
        return sorted({(t.scene_id, t.im_id) for t in self.targets()})

    def _image_size(self, scene_id: int, im_id: int) -> tuple[int, int]:
        cam = self.dataset.split_camera(self.path.name)
        if cam is not None:
            return cam.width, cam.height
        if scene_id not in self._size_cache:
            import cv2

            scene = self._scene(scene_id)
            img = _read_image(scene.image_path("depth", im_id), cv2.IMREAD_UNCHANGED)
            self._size_cache[scene_id] = (img.shape[1], img.shape[0])
        return self._size_cache[scene_id]

    def _size_mismatch(self, scene_id: int, im_id: int, what: str, shape: tuple[int, ...],
                       cam: CameraIntrinsics) -> str:
        """The message for an image whose size is not its camera's, naming where that size came from."""
        source = self.dataset.camera_file(self.path.name)
        where = f" ({source.name} gives the image size of {self.path.name}/)" if source is not None else ""
        return (f"{self._scene(scene_id).path}: image {im_id}: {what} is {shape[1]}x{shape[0]}, "
                f"camera says {cam.width}x{cam.height}{where}")

    def camera(self, scene_id: int, im_id: int) -> tuple[CameraIntrinsics, float]:
        """Intrinsics and depth_scale (mm per depth unit) of one image."""
        scene = self._scene(scene_id)
        if int(im_id) not in scene.camera_json:
            raise DatasetError(f"{scene.path / 'scene_camera.json'}: no camera entry: image {im_id} is not in "
                               "scene_camera.json")
        try:
            entry = scene.camera_json[int(im_id)]
            K = entry["cam_K"]
        except (KeyError, TypeError):
            raise DatasetError(f"{_at_entry(scene.path / 'scene_camera.json', im_id)}: no cam_K for image {im_id}"
                               ) from None
        width, height = self._image_size(scene_id, im_id)
        try:
            cam = CameraIntrinsics.from_K(K, width, height)
            if not (-0.5 <= cam.cx <= width - 0.5 and -0.5 <= cam.cy <= height - 0.5):
                raise ValueError(f"cam_K's principal point (cx {cam.cx:g}, cy {cam.cy:g}) lies outside the "
                                 f"{width}x{height} image: is cam_K that of another image size?")
            depth_scale = float(entry.get("depth_scale", 1.0))
            if not (np.isfinite(depth_scale) and depth_scale > 0):
                raise ValueError(f"depth_scale must be a positive number, got {depth_scale}")
        except _ENTRY_ERRORS as exc:
            raise _FormatError(f"{_at_entry(scene.path / 'scene_camera.json', im_id)}: image {im_id}: {exc}") from None
        return cam, depth_scale

    def image_file(self, scene_id: int, im_id: int, folder: str = "depth") -> Path:
        """The file of one image in ``folder`` ("depth", "rgb", "gray"); DatasetError when missing."""
        return self._scene(scene_id).image_path(folder, im_id)

    def frame(self, scene_id: int, im_id: int, *, depth_optional: bool = False) -> Frame:
        """Load one image pair (RGB and depth in mm) as a :class:`Frame`, its targets' counts in ``instances``.

        ``depth_optional``: a scene with no ``depth/`` folder at all (an RGB-only split, such as
        ``posekit lmo-photos`` writes) gives frames whose depth is 0 everywhere (no measurement),
        for the stages that read the colour image only (``posekit detect``). A missing image
        inside a ``depth/`` folder is an error either way.
        """
        import cv2

        scene = self._scene(scene_id)
        cam, depth_scale = self.camera(scene_id, im_id)
        img = _read_image(scene.image_path(scene.image_folder, im_id), cv2.IMREAD_UNCHANGED)
        if img.dtype == np.uint16:  # 16-bit gray (ITODD) -> 8 bit
            img = (img >> 8).astype(np.uint8)
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        elif img.shape[2] == 4:
            img = img[:, :, :3]
        rgb = np.ascontiguousarray(img[:, :, ::-1])
        if depth_optional and not self.has_depth(scene_id):
            depth = np.zeros((cam.height, cam.width), np.float32)
        else:
            depth = self._depth_mm(scene_id, im_id, depth_scale)
        for what, arr in (("rgb", rgb), ("depth", depth)):
            if arr.shape[:2] != (cam.height, cam.width):
                raise DatasetError(self._size_mismatch(scene_id, im_id, what, arr.shape, cam))
        return Frame(scene_id, im_id, cam, rgb, depth, self.instance_counts(scene_id, im_id))

    def _depth_mm(self, scene_id: int, im_id: int, depth_scale: float) -> np.ndarray:
        """(H, W) float32 depth of one image in mm (0: no depth)."""
        import cv2

        depth_path = self._scene(scene_id).image_path("depth", im_id)
        raw = _read_image(depth_path, cv2.IMREAD_UNCHANGED)
        if raw.ndim != 2:
            raise DatasetError(f"{depth_path}: depth must be a single-channel image, got shape {raw.shape}")
        if raw.dtype == np.uint8:  # 255 steps: a picture of the depth, not the measurement (BOP's is 16-bit)
            raise _FormatError(f"{depth_path}: depth is an 8-bit image; it must be the sensor's 16-bit depth "
                               "(or 32-bit float), in units of scene_camera.json's depth_scale millimetres")
        depth = raw.astype(np.float32) * depth_scale
        if raw.dtype.kind == "f":  # float depth marks a missing measurement NaN (or inf): no depth, as 0 is
            depth[~np.isfinite(depth)] = 0.0
        return depth

    def check_depth_scale(self, keys: Sequence[tuple[int, int]] | None = None,
                          images: int = 3) -> GroundTruthCheck | None:
        """A :class:`DatasetError` when the depth images disagree with the ground truth by a unit factor.

        The pose search reads depth in millimetres (the depth image times scene_camera.json's
        ``depth_scale``); a missing or wrong ``depth_scale`` (T-LESS and YCB-V need 0.1) or a
        scene_gt.json in metres gives no poses or AR 0, silently. This projects each ground-truth
        object's mesh vertices with its pose and compares the depth image at those pixels with the
        vertices' distance from the camera (their median ratio is about 1, or a little below where
        objects are occluded). A ratio beyond :data:`DEPTH_TOLERANCE` either way is refused, as is
        ground truth that projects almost entirely outside the images (a wrong ``cam_K``).

        Checks the first ``images`` images of ``keys`` (default: the split's targets) that have
        ground truth and readable depth, once per split object; a split without ground truth is not
        checked. Images that fail to read are passed over (a run reports them itself).

        Returns what it measured (:class:`GroundTruthCheck`), or None when nothing could be compared.
        """
        keys = list(keys) if keys is not None else self.target_keys()
        rgb_only = self.scenes_without_depth(keys)
        if rgb_only:  # every image would be skipped, one by one, after the models were built
            folders = ", ".join(str(self._scene(sid).path) for sid in rgb_only[:3])
            folders += " ..." if len(rgb_only) > 3 else ""
            raise DatasetError(f"{folders}: no depth/ folder (an RGB-only split, such as `posekit lmo-photos` writes); "
                               "the pose stage needs the depth images, while `posekit detect` scores a detector on "
                               "the colour images alone")
        if self._depth_checked:
            return self._depth_report
        ratios, inside, total, used = [], 0, 0, []
        boxes: list[tuple[float, float]] = []  # per instance: projected / recorded box size, centre offset
        vertices: dict[int, np.ndarray] = {}
        format_errors: list[_FormatError] = []
        for sid, im in keys[: 10 * images]:
            if len(used) == images:
                break
            try:
                gts = self.gt(sid, im)
                if not gts:
                    continue
                cam, depth_scale = self.camera(sid, im)
                depth = self._depth_mm(sid, im, depth_scale)
                for g in gts:
                    if g.obj_id not in vertices:
                        vertices[g.obj_id] = self.dataset.model_vertices(g.obj_id)
            except _FormatError as exc:
                format_errors.append(exc)
                continue
            except DatasetError:
                continue
            if depth.shape != (cam.height, cam.width):  # each image skipped by frame(); all of them: refused
                format_errors.append(_FormatError(self._size_mismatch(sid, im, "depth", depth.shape, cam)))
                continue
            used.append((sid, im, depth_scale))
            infos = self._scene(sid).gt_info_json.get(int(im), [])
            for g in gts:
                v = vertices[g.obj_id]
                p = g.pose.apply(v)
                p = p[p[:, 2] > 0]
                uv = cam.project(p)
                u, w = np.round(uv).astype(np.int64).T
                ok = (u >= 0) & (u < cam.width) & (w >= 0) & (w < cam.height)
                total += len(v)
                inside += int(ok.sum())
                d = depth[w[ok], u[ok]]
                ratios.append(d[d > 0] / p[ok][d > 0, 2])
                box = _recorded_box(infos, g.gt_index, cam)
                if box is not None and len(uv):
                    boxes.append(_box_agreement(uv, box))
        self._depth_checked = True
        if not used and format_errors:
            raise format_errors[0]  # no checked image has a usable camera and depth: refused before any work
        if not used or total == 0:
            return
        sid, im, depth_scale = used[0]
        where = self._scene(sid).path / "scene_camera.json"
        images_used = ", ".join(f"{s}/{i}" for s, i, _ in used)
        if inside < 0.05 * total:
            raise DatasetError(
                f"{where}: only {100 * inside / total:.1f} % of the ground-truth objects' points project into "
                f"images {images_used} (scene/image) with their cam_K: check cam_K (fx, fy, cx, cy in pixels, "
                f"for this image size) and the poses in scene_gt.json")
        r = np.concatenate(ratios) if ratios else np.empty(0)
        measured = float(np.median(r)) if len(r) >= 50 else None  # None: too little depth on the objects to tell
        ratio = 1.0 if measured is None else measured
        if 1 / DEPTH_TOLERANCE <= ratio <= DEPTH_TOLERANCE:
            size, offset = self._check_boxes(boxes, where, images_used)
            self._depth_report = GroundTruthCheck(images_used, measured, len(r), size, offset, len(boxes))
            return self._depth_report
        suggest = depth_scale / ratio
        nice = 10.0 ** np.round(np.log10(suggest))
        hint = (f"if the depth is right, scene_gt.json's cam_t_m2c is in another unit than millimetres; "
                f"if not, depth_scale (millimetres per depth unit) should be about {suggest:.3g}")
        if 0.8 < suggest / nice < 1.25:
            hint += f" (set \"depth_scale\": {nice:g} for every image in scene_camera.json)"
        raise DatasetError(
            f"{where}: with depth_scale {depth_scale:g} the depth at the ground-truth objects is {ratio:.3g}x "
            f"their distance from the camera (median of {len(r)} mesh points in images {images_used}, scene/image); "
            f"{hint}")

    def _check_boxes(self, boxes: list[tuple[float, float]], where: Path,
                     images_used: str) -> tuple[float | None, float | None]:
        """Refuse ground-truth objects whose projection disagrees with scene_gt_info.json's ``bbox_obj``.

        Depth agrees with the ground truth's distances whatever the meshes' unit, so a mesh in metres
        (with a models_info.json in metres too) passes every other check and gives no poses. Its
        projection at the ground-truth pose, though, is 1000x smaller than the box BOP recorded for it.
        A cam_K of another image size scales and shifts the projections likewise. Returns the
        median size ratio and centre offset, (None, None) with fewer than 3 boxes to compare.
        """
        if len(boxes) < 3:
            return None, None
        size, offset = (float(np.median(col)) for col in np.asarray(boxes).T)
        info = where.parent / "scene_gt_info.json"
        said = (f"the ground-truth objects' meshes, projected with their poses and cam_K, are {size:.3g}x the size "
                f"of their boxes in {info} (bbox_obj; median of {len(boxes)} instances in images {images_used}, "
                "scene/image)")
        if not 1 / BOX_TOLERANCE <= size <= BOX_TOLERANCE:
            from ..geometry import likely_unit

            unit = likely_unit(1 / size)
            if unit is not None:
                hint = (f"the meshes look like they are in {unit[1]}: BOP meshes are in millimetres, so scale the "
                        f"vertices of models/ and models_eval/ and models_info.json's sizes by {unit[0]:g}")
            else:
                hint = f"check cam_K in {where} (is it for this image size?) and the meshes' unit (millimetres)"
            raise DatasetError(f"{said}; {hint}")
        if offset > 0.5:
            raise DatasetError(f"the ground-truth objects' meshes, projected with their poses and cam_K, lie "
                               f"{offset:.2f} box sizes away from their boxes in {info} (bbox_obj; median of "
                               f"{len(boxes)} instances in images {images_used}, scene/image): check cam_K (cx, "
                               f"cy) in {where}, and that scene_gt_info.json belongs to these poses")
        return size, offset

    def frames(self, keys: Sequence[tuple[int, int]] | None = None, *,
               depth_optional: bool = False) -> Iterator[Frame]:
        """Frames one at a time (never all in memory), in file order by default (``depth_optional``: see
        :meth:`frame`)."""
        for sid, im in keys if keys is not None else self.image_keys():
            yield self.frame(sid, im, depth_optional=depth_optional)

    def has_depth(self, scene_id: int) -> bool:
        """Whether the scene has a ``depth/`` folder (an RGB-only split has none)."""
        return (self._scene(scene_id).path / "depth").is_dir()

    def scenes_without_depth(self, keys: Sequence[tuple[int, int]]) -> list[int]:
        """The scenes of ``keys`` (scene_id, im_id) that have no ``depth/`` folder, sorted."""
        return [sid for sid in sorted({sid for sid, _ in keys}) if not self.has_depth(sid)]

    # -- ground truth ----------------------------------------------------------
    def gt(self, scene_id: int, im_id: int) -> list[GtInstance]:
        """Ground-truth instances of one image (empty when the split has no GT)."""
        scene = self._scene(scene_id)
        gts = scene.gt_json.get(int(im_id), [])
        infos = scene.gt_info_json.get(int(im_id), [])
        for name, value in (("scene_gt.json", gts), ("scene_gt_info.json", infos)):
            if not isinstance(value, list):
                raise DatasetError(f"{_at_entry(scene.path / name, im_id)}: image {im_id}: must be a list of "
                                   f"instances, got {type(value).__name__}")
        out = []
        for i, inst in enumerate(gts):
            try:
                R = np.asarray(inst["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                t = np.asarray(inst["cam_t_m2c"], dtype=np.float64).reshape(3)
                pose = Pose(R, t)
                obj_id = int(inst["obj_id"])
            except _ENTRY_ERRORS as exc:
                raise DatasetError(f"{_at_entry(scene.path / 'scene_gt.json', im_id)}: image {im_id}, instance {i}: "
                                   f"{exc!r}") from None
            try:
                info = infos[i] if i < len(infos) else {}
                box = info.get("bbox_visib")
                box = tuple(float(v) for v in box) if box is not None else None
                if box is not None and len(box) != 4:
                    raise ValueError(f"bbox_visib needs 4 numbers, got {len(box)}")
                visib = float(info.get("visib_fract", -1.0))
            except _ENTRY_ERRORS as exc:
                where = _at_entry(scene.path / "scene_gt_info.json", im_id)
                raise DatasetError(f"{where}: image {im_id}, instance {i}: {exc!r}") from None
            out.append(GtInstance(obj_id, pose, i, visib, box))
        return out

    def mask(self, scene_id: int, im_id: int, gt_index: int, visible: bool = True) -> np.ndarray:
        """(H, W) bool mask of one GT instance (``mask_visib`` or, if not visible, ``mask``)."""
        import cv2

        scene = self._scene(scene_id)
        folder = "mask_visib" if visible else "mask"
        path = scene.path / folder / f"{im_id:06d}_{gt_index:06d}.png"
        return _read_image(path, cv2.IMREAD_GRAYSCALE) > 127

    @property
    def obj_ids(self) -> list[int]:
        return self.dataset.obj_ids

    @property
    def models(self) -> dict[int, ObjectModel]:
        return self.dataset.models()


class BopDataset:
    """A BOP dataset folder: models plus splits of scenes.

    Args:
        root: the dataset folder.
        models_folder: the folder of ``root`` holding the object meshes and models_info.json;
            default :func:`find_models_folder` (``models/``, or T-LESS's ``models_cad/``).
    """

    def __init__(self, root: str | Path, models_folder: str | None = None) -> None:
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root}: dataset folder not found")
        if models_folder is None:
            models_folder = find_models_folder(root)
        elif not (root / models_folder).is_dir():
            raise DatasetError(f"{root / models_folder}: models folder not found")
        self.root = root
        #: The folder of ``root`` with the object meshes (``models``, ``models_cad``, ...).
        self.models_folder = models_folder

    @property
    def name(self) -> str:
        return self.root.name

    def __repr__(self) -> str:
        return f"BopDataset({str(self.root)!r})"

    @functools.cached_property
    def models_info(self) -> dict[int, dict[str, Any]]:
        """models/models_info.json (in :attr:`models_folder`): diameter and symmetries per obj_id."""
        return self._models_info(self.models_folder)

    @functools.cache
    def _models_info(self, folder: str) -> dict[int, dict[str, Any]]:
        """``folder``/models_info.json, read and checked once."""
        path = self.root / folder / "models_info.json"
        info = _int_keyed(path, load_json(path), "object")
        for obj_id, entry in info.items():
            if not isinstance(entry, dict):
                raise DatasetError(f"{path}: object {obj_id}: entry must be a JSON object, got {type(entry).__name__}")
        return info

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    @functools.cached_property
    def geometric_symmetry_info(self) -> dict[int, dict[str, Any]] | None:
        path = self.root / self.models_folder / GEOMETRIC_SYMMETRIES_FILE
        if not path.exists():
            return None
        return _int_keyed(path, load_json(path), "object")

    def camera_file(self, split_folder: str | None = None) -> Path | None:
        """The root camera*.json that holds for ``split_folder``'s images, if one does.

        ``camera_TYPE.json`` for a split folder ``NAME_TYPE`` (``test_primesense``: HB and
        T-LESS ship one file per sensor, as bop_toolkit reads them), else ``camera.json``,
        else the only camera*.json. None where that leaves several (YCB-V's camera_uw.json
        and camera_cmu.json for its test/): the images then give their size.
        """
        files = {p.name: p for p in self.root.glob("camera*.json") if p.is_file()}
        if split_folder and "_" in split_folder:
            typed = f"camera_{split_folder.split('_', 1)[1]}.json"
            if typed in files:
                return files[typed]
        if "camera.json" in files:
            return files["camera.json"]
        return next(iter(files.values())) if len(files) == 1 else None

    @functools.cache
    def split_camera(self, split_folder: str | None = None) -> CameraIntrinsics | None:
        """Intrinsics and image size of :meth:`camera_file` (``split_folder``'s images), if any."""
        path = self.camera_file(split_folder)
        if path is None:
            return None
        raw = load_json(path)
        try:
            return CameraIntrinsics(raw["fx"], raw["fy"], raw["cx"], raw["cy"], raw["width"], raw["height"])
        except _ENTRY_ERRORS as exc:
            raise DatasetError(f"{path}: needs fx, fy, cx, cy, width, height ({exc})") from None

    @property
    def default_camera(self) -> CameraIntrinsics | None:
        """Intrinsics of the root camera.json (or the only camera*.json), if any."""
        return self.split_camera(None)

    def _load_models(self, folder: str) -> dict[int, ObjectModel]:
        """The meshes of ``folder``, with diameters and symmetries from its own models_info.json
        when it has one (models_eval/ does in BOP: the evaluation uses it), else models/'s."""
        from .ply import read_mesh

        models = {}
        geo = self.geometric_symmetry_info
        info_folder = folder if (self.root / folder / "models_info.json").is_file() else self.models_folder
        info_path = self.root / info_folder / "models_info.json"
        for obj_id, info in self._models_info(info_folder).items():
            path = self.root / folder / f"obj_{obj_id:06d}.ply"
            mesh = consistently_wound(read_mesh(path), path, obj_id)
            if "diameter" not in info:
                raise DatasetError(f"{info_path}: object {obj_id} has no diameter")
            try:
                syms = symmetry_transforms(info, BOP_EVAL_STEP)
                geo_syms = symmetry_transforms(geo[obj_id], GEOMETRIC_STEP) if geo and obj_id in geo else None
            except _ENTRY_ERRORS as exc:
                raise DatasetError(f"{info_path}: bad symmetries of object {obj_id}: {exc}") from None
            try:
                models[obj_id] = ObjectModel(obj_id, mesh, float(info["diameter"]), syms, geo_syms)
            except _ENTRY_ERRORS as exc:
                raise DatasetError(f"{info_path}: object {obj_id}: {exc}") from None
            check_mesh(info_path, obj_id, path, mesh, models[obj_id].diameter)
        return models

    def model_vertices(self, obj_id: int, count: int = 400) -> np.ndarray:
        """About ``count`` float64 vertices (every k-th) of object ``obj_id``'s mesh in models/, without
        loading the other objects; DatasetError when the object or its mesh is missing."""
        from .ply import read_vertices

        if int(obj_id) not in self.models_info:
            raise DatasetError(f"{self.root / self.models_folder / 'models_info.json'}: no object {obj_id}")
        v = read_vertices(self.root / self.models_folder / f"obj_{int(obj_id):06d}.ply")
        return v[:: max(1, len(v) // count)].astype(np.float64)

    @functools.cache
    def models(self) -> dict[int, ObjectModel]:
        """All object models (meshes from models/, or :attr:`models_folder`), loaded once."""
        return self._load_models(self.models_folder)

    @functools.cache
    def models_eval(self) -> dict[int, ObjectModel]:
        """The evaluation models (models_eval/ when present, else models/)."""
        if (self.root / "models_eval").is_dir():
            return self._load_models("models_eval")
        return self.models()

    @property
    def splits(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("models")
                      and any(c.is_dir() and c.name.isdigit() for c in p.iterdir()))

    def has_split(self, name: str) -> bool:
        try:
            self._split_path(name)
            return True
        except DatasetError:
            return False

    def _split_path(self, name: str) -> Path:
        path = self.root / name
        if path.is_dir():
            return path
        typed = sorted(p for p in self.root.glob(f"{name}_*") if p.is_dir())  # test_primesense, ...
        if len(typed) == 1:
            return typed[0]
        if typed:
            # HB: val_kinect/ and val_primesense/ beside test_primesense/: the test split's sensor, as BOP evaluates
            sensors = {p.name.split("_", 1)[1] for p in self.root.glob("test_*") if p.is_dir()}
            match = [p for p in typed if p.name.split("_", 1)[1] in sensors]
            if len(sensors) == 1 and len(match) == 1:
                return match[0]
            raise DatasetError(f"{self.root}: split {name!r} is one of {len(typed)} sensors' "
                               f"({', '.join(p.name for p in typed)}); give one of them")
        have = ", ".join(self.splits) or "none"
        raise DatasetError(f"{self.root}: no split {name!r} (splits here: {have})")

    @functools.cache
    def split(self, name: str) -> BopSplit:
        """The split folder ``name`` (or its single typed variant, e.g. ``test_primesense``)."""
        return BopSplit(self, name, self._split_path(name))


#: How far (as a ratio, either way) models_info.json's diameter may be from the mesh's own before it is an error.
DIAMETER_TOLERANCE = 1.5

#: A mesh whose faces enclose a negative volume beyond this fraction of its convex hull's is inside out.
INSIDE_OUT_FRACTION = 0.2

#: A mesh smaller than this (mm, largest distance between two vertices) is refused as one in metres.
MIN_DIAMETER_MM = 1.0

#: :meth:`BopSplit.check_depth_scale` refuses depth at more than this factor from the ground truth's distance.
DEPTH_TOLERANCE = 2.0

#: ... and projected ground-truth objects at more than this factor from the size of their recorded boxes.
BOX_TOLERANCE = 1.5

#: Recorded boxes (bbox_obj) smaller than this many pixels on a side are not compared (rounding).
MIN_BOX_PX = 8


def _recorded_box(infos: Any, index: int, cam: CameraIntrinsics) -> tuple[float, float, float, float] | None:
    """scene_gt_info.json's ``bbox_obj`` (x, y, w, h) of instance ``index`` when it is well inside the image
    (a box the image border clips says less about the object's size) and at least :data:`MIN_BOX_PX` wide."""
    try:
        x, y, w, h = (float(v) for v in infos[index]["bbox_obj"])
    except (*_ENTRY_ERRORS, OverflowError):
        return None
    if min(w, h) < MIN_BOX_PX or x < 1 or y < 1 or x + w > cam.width - 1 or y + h > cam.height - 1:
        return None
    return x, y, w, h


def _box_agreement(uv: np.ndarray, box: tuple[float, float, float, float]) -> tuple[float, float]:
    """(size ratio, centre offset) of the projected vertices' box against a recorded (x, y, w, h) box:
    the ratio of the square roots of the areas, and the distance between the centres over the recorded
    box's size. bop_toolkit records a box as its first pixel and the distance to its last (w = x_max - x_min),
    which is the span of the projected vertices to within a pixel."""
    x, y, w, h = box
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    pw, ph = hi - lo
    size = float(np.sqrt(pw * ph / (w * h)))
    centre = (lo + hi) / 2.0
    offset = float(np.hypot(centre[0] - (x + w / 2.0), centre[1] - (y + h / 2.0)) / np.sqrt(w * h))
    return size, offset


def consistently_wound(mesh: Mesh, mesh_path: Path, obj_id: int) -> Mesh:
    """The mesh with its faces wound consistently and outwards, where some were wound against their neighbours.

    The pose search takes its model normals from the winding: 30 % of the faces of lmo-like's object 1
    reversed at random cost AR 0.774 -> 0.723 on three images, silently. Such faces are reversed here
    (trimesh's winding repair, then outwards by the enclosed volume), with a RuntimeWarning naming the
    file; the file itself is left as it is. A mesh wound consistently, open or closed, is returned as it
    is (an inside-out one is :func:`check_orientation`'s to refuse).
    """
    from dataclasses import replace

    from ..geometry import enclosed_volume, inconsistent_faces

    if inconsistent_faces(mesh.vertices, mesh.faces) == 0:
        return mesh
    import warnings

    import trimesh

    tm = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), process=False)
    tm.merge_vertices()  # texture seams: one vertex where the positions agree, the faces in their order
    before = tm.faces.copy()
    trimesh.repair.fix_winding(tm)
    flip = (tm.faces != before).any(axis=1)
    faces = np.array(mesh.faces)
    faces[flip] = faces[flip][:, ::-1]
    if enclosed_volume(mesh.vertices, faces) < 0:
        faces, flip = faces[:, ::-1].copy(), ~flip
    if not flip.any():
        return mesh
    warnings.warn(f"{mesh_path}: {int(flip.sum())} of object {obj_id}'s {len(faces)} faces were wound against "
                  "their neighbours; posekit reverses them as it reads the mesh (the file is left as it is: "
                  "another tool may read it wrong)", RuntimeWarning, stacklevel=2)
    return replace(mesh, faces=faces.astype(np.asarray(mesh.faces).dtype))


def check_mesh(info_path: Path, obj_id: int, mesh_path: Path, mesh: Mesh, diameter: float) -> None:
    """Every check of an object's mesh as it is read (after :func:`consistently_wound`): its size against
    ``diameter`` and its unit (:func:`check_diameter`), and its orientation (:func:`check_orientation`)."""
    check_diameter(info_path, obj_id, mesh_path, mesh.vertices, diameter)
    check_orientation(mesh_path, obj_id, mesh.vertices, mesh.faces)


def check_orientation(mesh_path: Path, obj_id: int, vertices: np.ndarray, faces: np.ndarray) -> None:
    """A :class:`DatasetError` when the mesh is inside out: its faces wound clockwise seen from outside.

    The pose search takes the model's surface normals from the faces' winding; wound the other way they
    point inwards, where the depth image's point outwards, and no pose matches (AR 0.03 instead of 0.77
    on three lmo-like images, silently). The enclosed (signed) volume tells: positive for a mesh wound
    outwards, negative inside out. A closed mesh with a negative volume is refused; an open one's volume
    depends on its holes, so only one below -:data:`INSIDE_OUT_FRACTION` of its convex hull's volume.
    """
    from scipy.spatial import ConvexHull, QhullError

    from ..geometry import closed, enclosed_volume

    v = np.asarray(vertices, np.float64)
    volume = enclosed_volume(v, faces)
    if volume >= 0 or len(v) < 4:
        return
    try:
        hull = float(ConvexHull(v).volume)
    except (QhullError, ValueError):
        return  # flat: no inside
    if volume < -INSIDE_OUT_FRACTION * hull or closed(v, faces):
        raise DatasetError(
            f"{mesh_path}: object {obj_id}'s mesh is inside out: its faces are wound clockwise seen from outside "
            f"(the volume they enclose is {volume:.4g} mm^3, its convex hull's {hull:.4g}), so its normals point "
            "inwards and no pose would match the depth; reverse the vertex order of every face (BOP meshes wind "
            "counter-clockwise seen from outside)")


def check_diameter(info_path: Path, obj_id: int, mesh_path: Path, vertices: np.ndarray, diameter: float) -> None:
    """A :class:`DatasetError` when models_info.json's ``diameter`` is more than :data:`DIAMETER_TOLERANCE`
    times off from the mesh's own (the largest distance between two vertices).

    Every threshold of the pose search and of the BOP metrics is a fraction of the diameter, and the meshes
    must be in millimetres: a mesh in metres (or a stale diameter) gives no poses or wrong scores, silently.
    """
    from ..geometry import likely_unit, mesh_diameter

    actual = mesh_diameter(vertices)
    if actual <= 0:
        raise DatasetError(f"{mesh_path}: object {obj_id}'s mesh has all its vertices at one point")
    ratio = float(diameter) / actual
    if 1 / DIAMETER_TOLERANCE <= ratio <= DIAMETER_TOLERANCE:
        if actual < MIN_DIAMETER_MM:  # the diameter in the same wrong unit: no ground truth needed to tell
            raise DatasetError(f"{mesh_path}: object {obj_id} measures {actual:.4g} across (and {info_path.name} "
                               f"says {float(diameter):.4g}): under {MIN_DIAMETER_MM:g} mm, so the mesh is likely in "
                               "metres; BOP meshes and diameters are in millimetres: scale the vertices and "
                               f"{info_path.name}'s sizes by 1000")
        return
    unit = likely_unit(ratio)
    if unit is not None:
        hint = (f"the mesh looks like it is in {unit[1]} ({ratio:.4g}x too small): BOP meshes are in millimetres, "
                f"so scale its vertices by {unit[0]:g}")
    else:
        hint = (f"correct object {obj_id}'s diameter in {info_path.name} (BOP's is the mesh's own, {actual:.6g}) "
                "or give the mesh that belongs to it")
    raise DatasetError(f"{info_path}: object {obj_id} has diameter {float(diameter):.6g} mm, but its mesh "
                       f"{mesh_path} measures {actual:.6g} across (largest distance between two vertices); {hint}")
