"""Core value types of posekit.

All types are frozen dataclasses holding read-only numpy arrays. Units are
BOP's: millimetres for lengths, pixels for image coordinates. A pose maps
object (model) coordinates to camera coordinates, as BOP's ``cam_R_m2c`` and
``cam_t_m2c``: ``x_cam = R @ x_model + t``.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "CameraIntrinsics",
    "Pose",
    "Frame",
    "InstanceCounts",
    "Detection",
    "PoseHypothesis",
    "Mesh",
    "ObjectModel",
]

# Real BOP annotations are orthonormal to about 1e-3; accept a little more.
ROTATION_TOLERANCE = 1e-2


def _readonly(
    name: str,
    value: Any,
    dtype: Any | None = None,
    shape: tuple[int | None, ...] | None = None,
) -> np.ndarray:
    """Return ``value`` as a read-only array, validating dtype and shape.

    ``shape`` entries that are None match any length.
    """
    arr = np.array(value, dtype=dtype, copy=True) if dtype is not None else np.array(value, copy=True)
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, arr.shape))
        if not ok:
            want = "x".join("N" if s is None else str(s) for s in shape)
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    arr.flags.writeable = False
    return arr


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole camera: focal lengths and principal point in pixels, image size.

    Pixel ``(u, v)`` of camera point ``(x, y, z)`` is
    ``u = fx * x / z + cx``, ``v = fy * y / z + cy`` (BOP's convention: the
    centre of the top-left pixel is at (0, 0)).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for key in ("fx", "fy", "cx", "cy"):
            val = float(getattr(self, key))
            if not math.isfinite(val):
                raise ValueError(f"camera {key} must be finite, got {val}")
            _set(self, key, val)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        for key in ("width", "height"):
            val = getattr(self, key)
            if int(val) != val or int(val) <= 0:
                raise ValueError(f"camera {key} must be a positive integer, got {val}")
            _set(self, key, int(val))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: Any, width: int, height: int) -> CameraIntrinsics:
        """Build from a (3, 3) matrix (or its 9 row-major values).

        ValueError unless K has the layout of a pinhole camera without skew, ``[[fx, 0, cx],
        [0, fy, cy], [0, 0, 1]]``: a transposed (column-major) K, or one of another model, would
        otherwise be read as some other camera and give wrong poses without a word.
        """
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        values = ", ".join(f"{v:g}" for v in K.ravel())
        if K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1 or K[1, 0] != 0:
            hint = (" (it looks transposed: list K row by row)" if K[0, 1] == 0 and K[0, 2] == 0 and K[1, 2] == 0
                    and K[2, 2] == 1 else "")
            raise ValueError(f"cam_K must be [fx, 0, cx, 0, fy, cy, 0, 0, 1] row by row, got [{values}]{hint}")
        if abs(K[0, 1]) > 1e-3 * abs(K[0, 0]):
            raise ValueError(f"cam_K has a skew of {K[0, 1]:g} (its second value, [{values}]); posekit's camera "
                             "model has none: set it to 0 where it is negligible, else resample the images to a "
                             "camera without skew")
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)

    def scaled(self, factor: float) -> CameraIntrinsics:
        """The same camera for an image resized by ``factor``."""
        return CameraIntrinsics(
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            round(self.width * factor),
            round(self.height * factor),
        )

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project (N, 3) camera points in mm to (N, 2) pixel coordinates."""
        p = np.asarray(points, dtype=np.float64)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def backproject(self, depth: np.ndarray) -> np.ndarray:
        """Back-project an (H, W) depth image in mm to (H, W, 3) camera points.

        Pixels with depth 0 give the point (0, 0, 0).
        """
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth must be {self.height}x{self.width}, got {depth.shape}")
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float32)
        x = (u - self.cx) / self.fx * depth
        y = (v - self.cy) / self.fy * depth
        return np.stack([x, y, depth], axis=-1)


@dataclass(frozen=True)
class Pose:
    """Rigid transform from object to camera coordinates.

    Attributes:
        R: (3, 3) float64 rotation (orthonormal to 1e-2, det +1).
        t: (3,) float64 translation in mm.
    """

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = _readonly("Pose.R", self.R, np.float64, (3, 3))
        t = _readonly("Pose.t", np.reshape(self.t, -1), np.float64, (3,))
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise ValueError("Pose R and t must be finite")
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
            raise ValueError(
                f"Pose.R is not a rotation (|R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.3g})"
            )
        _set(self, "R", R)
        _set(self, "t", t)

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, T: Any) -> Pose:
        """From a (4, 4) homogeneous matrix."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"pose matrix must be 4x4, got {T.shape}")
        return cls(T[:3, :3], T[:3, 3])

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) float64 homogeneous matrix."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def compose(self, other: Pose) -> Pose:
        """``self * other``: apply ``other`` first, then ``self``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def __matmul__(self, other: Pose) -> Pose:
        return self.compose(other)

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform (N, 3) points: ``R @ p + t`` for each row."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def rotation_error_deg(self, other: Pose) -> float:
        """Geodesic angle between the two rotations, in degrees."""
        c = (np.trace(self.R.T @ other.R) - 1.0) / 2.0
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    def translation_error(self, other: Pose) -> float:
        """Euclidean distance between the translations, in mm."""
        return float(np.linalg.norm(self.t - other.t))


@dataclass(frozen=True)
class Frame:
    """One RGB-D image.

    Attributes:
        scene_id, im_id: BOP identifiers.
        camera: intrinsics; ``width`` x ``height`` must match the images.
        rgb: (H, W, 3) uint8 colour image (gray datasets replicate one channel).
        depth: (H, W) float32 depth in mm; 0 marks missing depth.
        instances: the image's targets, obj_id -> number of instances (BOP 19's
            ``inst_count``: the evaluation counts only the best that many estimates
            per object). :meth:`BopSplit.frame <posekit.datasets.BopSplit.frame>`
            fills it from the split's targets; empty when unknown, and then no
            plugin caps its work by it. Read-only (:class:`InstanceCounts`).
    """

    scene_id: int
    im_id: int
    camera: CameraIntrinsics
    rgb: np.ndarray
    depth: np.ndarray
    instances: Mapping[int, int] | None = None

    def __post_init__(self) -> None:
        h, w = self.camera.height, self.camera.width
        rgb = np.asarray(self.rgb)
        if rgb.dtype != np.uint8:
            raise ValueError(f"Frame.rgb must be uint8, got {rgb.dtype}")
        rgb = _readonly("Frame.rgb", rgb, np.uint8, (h, w, 3))
        depth = _readonly("Frame.depth", self.depth, np.float32, (h, w))
        if not np.isfinite(depth).all():
            depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
            depth.flags.writeable = False
        _set(self, "rgb", rgb)
        _set(self, "depth", depth)
        _set(self, "scene_id", int(self.scene_id))
        _set(self, "im_id", int(self.im_id))
        _set(self, "instances", InstanceCounts(self.instances or {}))

    @property
    def key(self) -> tuple[int, int]:
        return (self.scene_id, self.im_id)


class InstanceCounts(Mapping):
    """A read-only obj_id -> instance count mapping (picklable, unlike ``types.MappingProxyType``).

    Raises:
        ValueError: a count below 1, or an id or count that is not an integer.
    """

    __slots__ = ("_counts",)

    def __init__(self, counts: Mapping[int, int] | None = None) -> None:
        out: dict[int, int] = {}
        for obj_id, n in dict(counts or {}).items():
            if isinstance(n, bool) or int(n) != n or int(n) < 1 or isinstance(obj_id, bool) or int(obj_id) != obj_id:
                raise ValueError(f"Frame.instances: obj_id {obj_id!r}: give an integer count >= 1, got {n!r}")
            out[int(obj_id)] = int(n)
        object.__setattr__(self, "_counts", out)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("InstanceCounts is read-only")

    def __getitem__(self, obj_id: int) -> int:
        return self._counts[obj_id]

    def __iter__(self) -> Iterator[int]:
        return iter(self._counts)

    def __len__(self) -> int:
        return len(self._counts)

    def __repr__(self) -> str:
        return f"InstanceCounts({self._counts!r})"

    def caps(self, per_instance: int) -> dict[int, int]:
        """obj_id -> ``per_instance`` x its count: how many estimates per object are worth the work
        (BOP 19 scores only the best ``inst_count``); empty when ``per_instance`` <= 0."""
        return {o: per_instance * n for o, n in self._counts.items()} if per_instance > 0 else {}

    def __reduce__(self):
        return (InstanceCounts, (dict(self._counts),))


def bbox_from_mask(mask: np.ndarray) -> tuple[float, float, float, float]:
    """Tight (x, y, w, h) box of a boolean mask in pixels; zeros when empty."""
    ys = np.flatnonzero(mask.any(axis=1))
    xs = np.flatnonzero(mask.any(axis=0))
    if len(xs) == 0:
        return (0.0, 0.0, 0.0, 0.0)
    return (float(xs[0]), float(ys[0]), float(xs[-1] - xs[0] + 1), float(ys[-1] - ys[0] + 1))


@dataclass(frozen=True)
class Detection:
    """One object instance found in an image.

    Attributes:
        obj_id: the dataset's object id.
        score: confidence in [0, 1].
        mask: (H, W) bool instance mask of the frame's size.
        bbox_xywh: box (x, y, width, height) in pixels.
    """

    obj_id: int
    score: float
    mask: np.ndarray
    bbox_xywh: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        score = float(self.score)
        if not (0.0 <= score <= 1.0):
            raise ValueError(f"Detection.score must be in [0, 1], got {score}")
        mask = np.asarray(self.mask)
        if mask.ndim != 2:
            raise ValueError(f"Detection.mask must be 2-D (H, W), got shape {mask.shape}")
        mask = _readonly("Detection.mask", mask.astype(bool, copy=False), bool)
        box = tuple(float(v) for v in self.bbox_xywh)
        if len(box) != 4 or not all(math.isfinite(v) for v in box) or box[2] < 0 or box[3] < 0:
            raise ValueError(f"Detection.bbox_xywh must be 4 finite values, w, h >= 0; got {self.bbox_xywh}")
        _set(self, "obj_id", int(self.obj_id))
        _set(self, "score", score)
        _set(self, "mask", mask)
        _set(self, "bbox_xywh", box)

    @classmethod
    def from_mask(cls, obj_id: int, score: float, mask: np.ndarray) -> Detection:
        """A detection whose box is the tight box of ``mask``."""
        mask = np.asarray(mask, dtype=bool)
        return cls(obj_id, score, mask, bbox_from_mask(mask))


@dataclass(frozen=True)
class PoseHypothesis:
    """An estimated pose of one object instance.

    Attributes:
        obj_id: the dataset's object id.
        pose: object-to-camera pose (mm).
        score: confidence in [0, 1]; the evaluation ranks by it.
        detection: the detection it came from, None for full-scene search.
    """

    obj_id: int
    pose: Pose
    score: float
    detection: Detection | None = None

    def __post_init__(self) -> None:
        score = float(self.score)
        if not (0.0 <= score <= 1.0) or not math.isfinite(score):
            raise ValueError(f"PoseHypothesis.score must be in [0, 1], got {score}")
        if not isinstance(self.pose, Pose):
            raise TypeError(f"PoseHypothesis.pose must be a Pose, got {type(self.pose).__name__}")
        _set(self, "obj_id", int(self.obj_id))
        _set(self, "score", score)


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in object coordinates (mm).

    Attributes:
        vertices: (N, 3) float32 positions in mm.
        faces: (M, 3) int32 vertex indices.
        vertex_normals: (N, 3) float32 unit normals, or None (computed on demand by users).
        vertex_colors: (N, 3) uint8 colours, or None.
        uv: (N, 2) float32 texture coordinates in [0, 1] (v up, as PLY), or None.
        texture: (h, w, 3) uint8 texture image, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = _readonly("Mesh.vertices", self.vertices, np.float32, (None, 3))
        f = _readonly("Mesh.faces", self.faces, np.int32, (None, 3))
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"Mesh.faces index outside 0..{len(v) - 1}")
        _set(self, "vertices", v)
        _set(self, "faces", f)
        n = len(v)
        if self.vertex_normals is not None:
            _set(self, "vertex_normals", _readonly("Mesh.vertex_normals", self.vertex_normals, np.float32, (n, 3)))
        if self.vertex_colors is not None:
            _set(self, "vertex_colors", _readonly("Mesh.vertex_colors", self.vertex_colors, np.uint8, (n, 3)))
        if self.uv is not None:
            _set(self, "uv", _readonly("Mesh.uv", self.uv, np.float32, (n, 2)))
        if self.texture is not None:
            _set(self, "texture", _readonly("Mesh.texture", self.texture, np.uint8, (None, None, 3)))
        if (self.uv is None) != (self.texture is None):
            raise ValueError("Mesh.uv and Mesh.texture must be given together")

    @property
    def is_textured(self) -> bool:
        return self.texture is not None or self.vertex_colors is not None


@dataclass(frozen=True)
class ObjectModel:
    """A rigid object of a dataset.

    Attributes:
        obj_id: the dataset's object id.
        mesh: its triangle mesh in mm.
        diameter: largest distance between two vertices, mm (models_info.json).
        symmetries: (K, 4, 4) float64 transforms S with ``pose * S`` equivalent
            to ``pose`` for the evaluation (BOP's symmetries, texture-aware;
            continuous ones discretised); always includes the identity first.
        geometric_symmetries: (K', 4, 4) shape-only symmetries (the texture may
            break them) or None when unknown; used by the featurepoint verifier.
    """

    obj_id: int
    mesh: Mesh
    diameter: float
    symmetries: np.ndarray = field(default_factory=lambda: np.eye(4)[None])
    geometric_symmetries: np.ndarray | None = None

    def __post_init__(self) -> None:
        d = float(self.diameter)
        if not (d > 0 and math.isfinite(d)):
            raise ValueError(f"ObjectModel.diameter must be positive, got {self.diameter}")
        _set(self, "diameter", d)
        _set(self, "obj_id", int(self.obj_id))
        _set(self, "symmetries", _symmetry_stack("ObjectModel.symmetries", self.symmetries))
        if self.geometric_symmetries is not None:
            _set(
                self,
                "geometric_symmetries",
                _symmetry_stack("ObjectModel.geometric_symmetries", self.geometric_symmetries),
            )


def _symmetry_stack(name: str, value: Any) -> np.ndarray:
    """Validate a (K, 4, 4) stack of rigid transforms, identity placed first."""
    arr = np.array(value, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or len(arr) == 0:
        raise ValueError(f"{name} must have shape Kx4x4, got {arr.shape}")
    is_eye = np.abs(arr - np.eye(4)).max(axis=(1, 2)) < 1e-9
    if not is_eye.any():
        arr = np.concatenate([np.eye(4)[None], arr])
    elif not is_eye[0]:
        first = int(np.flatnonzero(is_eye)[0])
        order = [first] + [i for i in range(len(arr)) if i != first]
        arr = arr[order]
    arr.flags.writeable = False
    return arr
