"""Small rendered scenes for the featurepoint verifier's tests: meshes, textures and frames made in code."""
from __future__ import annotations

import cv2
import numpy as np

from posekit.datasets.symmetry import rotation_about_axis, symmetry_transforms
from posekit.render import Light, Renderer
from posekit.types import CameraIntrinsics, Detection, Frame, Mesh, ObjectModel, Pose, PoseHypothesis

CAMERA = CameraIntrinsics(fx=572.4, fy=573.6, cx=159.5, cy=119.5, width=320, height=240)
#: A can's geometric symmetries: every 5 degrees about z, times the flip about x (144 transforms).
CAN_SPEC = {"symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]],
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
CAN_STEP_DEG = 5.0


def label_texture(seed: int = 0, size: tuple[int, int] = (256, 512)) -> np.ndarray:
    """(h, w, 3) uint8 label: random coloured rectangles, discs and lines (plenty of corners)."""
    rng = np.random.default_rng(seed)
    h, w = size
    img = np.full((h, w, 3), 230, np.uint8)
    for _ in range(60):
        colour = tuple(int(c) for c in rng.integers(0, 200, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        kind = rng.integers(3)
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(10, 50)), y + int(rng.integers(10, 50))), colour, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), int(rng.integers(5, 25)), colour, -1)
        else:
            cv2.line(img, (x, y), (int(rng.integers(0, w)), int(rng.integers(0, h))), colour, 4)
    return img


def cylinder(radius: float = 30.0, height: float = 80.0, n: int = 48, texture: np.ndarray | None = None,
             colour: tuple[int, int, int] | None = None) -> Mesh:
    """A closed cylinder about z, centred at the origin (mm).

    ``texture`` wraps around the side (u = angle / 2 pi, v = height; the seam's
    vertices are duplicated); the caps map to the texture's bottom and top rows.
    ``colour`` instead gives every vertex one colour; neither: an untextured mesh.
    """
    a = np.linspace(0.0, 2.0 * np.pi, n + 1)
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    vertices = np.concatenate([np.column_stack([ring, np.full(n + 1, -height / 2)]),
                               np.column_stack([ring, np.full(n + 1, height / 2)]),
                               [[0.0, 0.0, -height / 2], [0.0, 0.0, height / 2]]])
    b = np.arange(n)
    t = b + n + 1
    side = [np.stack([b, b + 1, t + 1], 1), np.stack([b, t + 1, t], 1)]
    caps = [np.stack([np.full(n, 2 * n + 2), b + 1, b], 1), np.stack([np.full(n, 2 * n + 3), t, t + 1], 1)]
    faces = np.concatenate(side + caps)
    uv = np.concatenate([np.column_stack([a / (2 * np.pi), np.zeros(n + 1)]),
                         np.column_stack([a / (2 * np.pi), np.ones(n + 1)]), [[0.0, 0.0], [0.0, 1.0]]])
    colors = None if colour is None else np.tile(np.asarray(colour, np.uint8), (len(vertices), 1))
    return Mesh(vertices.astype(np.float32), faces.astype(np.int32), vertex_colors=colors,
                uv=None if texture is None else uv.astype(np.float32), texture=texture)


def can_model(obj_id: int = 1, mesh: Mesh | None = None, geometric: bool = True) -> ObjectModel:
    """A cylinder model with the can's geometric symmetries (texture-aware ones: none)."""
    mesh = mesh if mesh is not None else cylinder(texture=label_texture())
    geo = symmetry_transforms(CAN_SPEC, np.radians(CAN_STEP_DEG / 2)) if geometric else None
    return ObjectModel(obj_id, mesh, float(np.hypot(60.0, 80.0)), geometric_symmetries=geo)


def about_z(deg: float) -> np.ndarray:
    """(4, 4) rotation by ``deg`` degrees about the model's z axis."""
    T = np.eye(4)
    T[:3, :3] = rotation_about_axis(np.radians([deg]), [0.0, 0.0, 1.0])[0]
    return T


def base_pose(z_mm: float = 420.0) -> Pose:
    """The cylinder lying across the view: its axis along the image's x, tilted 20 degrees towards the camera."""
    R = rotation_about_axis(np.radians([20.0]), [1.0, 0.0, 0.0])[0] @ rotation_about_axis(np.radians([90.0]),
                                                                                           [0.0, 1.0, 0.0])[0]
    return Pose(R, np.array([5.0, -4.0, z_mm]))


def background(seed: int = 1) -> np.ndarray:
    """(H, W, 3) uint8 smooth random clutter behind the object."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(40, 200, (CAMERA.height // 8, CAMERA.width // 8, 3)).astype(np.uint8)
    return cv2.resize(noise, (CAMERA.width, CAMERA.height), interpolation=cv2.INTER_LINEAR)


def render_scene(model: ObjectModel, pose: Pose, noise: float = 3.0, seed: int = 2) -> tuple[Frame, np.ndarray]:
    """A frame of ``model`` at ``pose`` (lit unlike the verifier's renders, blurred, noisy) and its mask."""
    out = Renderer({model.obj_id: model.mesh}).render(
        CAMERA, [(model.obj_id, pose)], lights=(Light((0.4, 0.6, 1.0), 0.6),), ambient=0.4, background=background())
    rgb = cv2.GaussianBlur(out.rgb, (0, 0), 0.6).astype(np.float64)
    rgb += np.random.default_rng(seed).normal(0.0, noise, rgb.shape)
    frame = Frame(0, 0, CAMERA, np.clip(rgb, 0, 255).astype(np.uint8), out.depth)
    return frame, out.mask(0)


def hypothesis(model: ObjectModel, pose: Pose, mask: np.ndarray, score: float = 0.8) -> PoseHypothesis:
    return PoseHypothesis(model.obj_id, pose, score, Detection.from_mask(model.obj_id, 1.0, mask))


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) of the rotation between two 3x3 rotations."""
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
