"""Writer of the BOP dataset format: the reader's layout, byte for byte deterministic."""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry import mesh_diameter
from ..types import CameraIntrinsics, Mesh, Pose, bbox_from_mask
from .bop import GEOMETRIC_SYMMETRIES_FILE, Target

__all__ = ["BopWriter", "GtWrite", "dump_json", "gt_info", "model_info"]


def dump_json(path: Path, data: Any) -> None:
    """Write JSON deterministically (fixed key order, 2-space indent, newline)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(data, indent=2, sort_keys=False)
    path.write_text(text + "\n", encoding="utf-8")


def model_info(mesh: Mesh) -> dict[str, Any]:
    """A models_info.json entry of a mesh: its diameter and its bounding box (min_x, size_x, ...), in its unit."""
    v = mesh.vertices.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    entry: dict[str, Any] = {"diameter": round(mesh_diameter(v), 6)}
    for axis, name in enumerate("xyz"):
        entry[f"min_{name}"] = round(float(lo[axis]), 6)
        entry[f"size_{name}"] = round(float(hi[axis] - lo[axis]), 6)
    return entry


def gt_info(mask: np.ndarray, mask_visib: np.ndarray, valid: np.ndarray | None = None) -> dict[str, Any]:
    """A scene_gt_info.json entry of one instance from its (H, W) bool masks; ``valid``: pixels with depth
    (None: all of them)."""
    full, vis = np.asarray(mask, bool), np.asarray(mask_visib, bool)
    n_all, n_vis = int(full.sum()), int(vis.sum())
    return {
        "bbox_obj": [int(v) for v in bbox_from_mask(full)] if n_all else [-1, -1, -1, -1],
        "bbox_visib": [int(v) for v in bbox_from_mask(vis)] if n_vis else [-1, -1, -1, -1],
        "px_count_all": n_all,
        "px_count_valid": n_all if valid is None else int((full & valid).sum()),
        "px_count_visib": n_vis,
        "visib_fract": round(n_vis / n_all, 6) if n_all else 0.0,
    }


@dataclass
class GtWrite:
    """One instance to write: its pose and masks (full projection and visible part)."""

    obj_id: int
    pose: Pose
    mask: np.ndarray
    mask_visib: np.ndarray


def _round(values: Any, digits: int = 8) -> list[float]:
    return [round(float(v), digits) for v in np.ravel(values)]


class BopWriter:
    """Writes models, scenes and targets under ``root`` in the BOP layout."""

    def __init__(self, root: str | Path, image_ext: str = ".png") -> None:
        self.root = Path(root)
        self.image_ext = image_ext

    def write_models(
        self,
        meshes: Mapping[int, Mesh],
        symmetries: Mapping[int, Mapping[str, Any]] | None = None,
        geometric_symmetries: Mapping[int, Mapping[str, Any]] | None = None,
        eval_meshes: Mapping[int, Mesh] | None = None,
    ) -> dict[int, dict[str, Any]]:
        """Write ``models/`` (PLY, textures, models_info.json) and optionally ``models_eval/``.

        ``symmetries`` holds models_info-style entries (``symmetries_discrete``,
        ``symmetries_continuous``) that the evaluation uses; ``geometric_symmetries``
        the shape-only ones, written to models/models_symmetries_geometric.json.
        """
        from .ply import write_ply

        folder = self.root / "models"
        folder.mkdir(parents=True, exist_ok=True)
        info: dict[str, Any] = {}
        for obj_id in sorted(meshes):
            mesh = meshes[obj_id]
            write_ply(folder / f"obj_{obj_id:06d}.ply", mesh, f"obj_{obj_id:06d}.png")
            entry = model_info(mesh)
            entry.update((symmetries or {}).get(obj_id, {}))
            info[str(obj_id)] = entry
        dump_json(folder / "models_info.json", info)
        if geometric_symmetries is not None:
            geo = {str(k): dict(geometric_symmetries.get(k, {})) for k in sorted(meshes)}
            dump_json(folder / GEOMETRIC_SYMMETRIES_FILE, geo)
        if eval_meshes is not None:
            eval_folder = self.root / "models_eval"
            eval_folder.mkdir(parents=True, exist_ok=True)
            for obj_id in sorted(eval_meshes):
                write_ply(eval_folder / f"obj_{obj_id:06d}.ply", eval_meshes[obj_id], f"obj_{obj_id:06d}.png")
            dump_json(eval_folder / "models_info.json", info)
        return {int(k): v for k, v in info.items()}

    def write_camera(self, camera: CameraIntrinsics, depth_scale: float) -> None:
        """The dataset's root camera.json (default intrinsics and image size)."""
        dump_json(self.root / "camera.json", {
            "cx": camera.cx, "cy": camera.cy, "depth_scale": depth_scale,
            "fx": camera.fx, "fy": camera.fy, "height": camera.height, "width": camera.width,
        })

    def scene(self, split: str, scene_id: int) -> SceneWriter:
        return SceneWriter(self.root / split / f"{scene_id:06d}", self.image_ext)

    def write_targets(self, targets: Sequence[Target]) -> None:
        dump_json(self.root / "test_targets_bop19.json", [
            {"im_id": t.im_id, "inst_count": t.inst_count, "obj_id": t.obj_id, "scene_id": t.scene_id}
            for t in targets
        ])


class SceneWriter:
    """Accumulates one scene's images; JSON files are written on :meth:`close`."""

    def __init__(self, path: Path, image_ext: str = ".png") -> None:
        self.path = path
        self.image_ext = image_ext
        self.camera: dict[str, Any] = {}
        self.gt: dict[str, Any] = {}
        self.gt_info: dict[str, Any] = {}
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (path / sub).mkdir(parents=True, exist_ok=True)

    def __enter__(self) -> SceneWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_image(
        self,
        im_id: int,
        rgb: np.ndarray,
        depth_mm: np.ndarray,
        camera: CameraIntrinsics,
        depth_scale: float,
        instances: Sequence[GtWrite],
        extra_camera: Mapping[str, Any] | None = None,
    ) -> None:
        """Write one image: rgb (H, W, 3) uint8, depth (H, W) mm, its GT instances and masks."""
        import cv2

        name = f"{im_id:06d}"
        cv2.imwrite(str(self.path / "rgb" / f"{name}{self.image_ext}"), np.ascontiguousarray(rgb[:, :, ::-1]))
        depth_units = np.clip(np.round(np.nan_to_num(depth_mm) / depth_scale), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(self.path / "depth" / f"{name}.png"), depth_units)
        cam_entry: dict[str, Any] = {"cam_K": _round(camera.K), "depth_scale": float(depth_scale)}
        cam_entry.update(extra_camera or {})
        self.camera[str(im_id)] = cam_entry
        gts, infos = [], []
        valid = depth_units > 0
        for i, inst in enumerate(instances):
            gts.append({"cam_R_m2c": _round(inst.pose.R), "cam_t_m2c": _round(inst.pose.t, 6), "obj_id": int(inst.obj_id)})
            full = np.asarray(inst.mask, bool)
            vis = np.asarray(inst.mask_visib, bool)
            cv2.imwrite(str(self.path / "mask" / f"{name}_{i:06d}.png"), full.astype(np.uint8) * 255)
            cv2.imwrite(str(self.path / "mask_visib" / f"{name}_{i:06d}.png"), vis.astype(np.uint8) * 255)
            infos.append(gt_info(full, vis, valid))
        self.gt[str(im_id)] = gts
        self.gt_info[str(im_id)] = infos

    def close(self) -> None:
        dump_json(self.path / "scene_camera.json", self.camera)
        dump_json(self.path / "scene_gt.json", self.gt)
        dump_json(self.path / "scene_gt_info.json", self.gt_info)
