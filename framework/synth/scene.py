"""Scenes: targets and distractors dropped on a table (or into a bin), walls, lights, cameras.

The world frame has z up and the table top at z = 0; lengths are mm. A scene
is built once (its physics settles once) and then seen by several cameras,
as the scenes of the BOP datasets are.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..render import Light, ModelRaycaster, RenderOutput
from ..types import CameraIntrinsics, Mesh, Pose
from . import textures as tx
from .meshes import lathe, make_mesh, textured_box, ycb_mesh
from .objects import DISTRACTOR_YCB
from .physics import DropBody, StaticBox, drop_heights, hull_points, settle
from .profiles import Profile

__all__ = ["SceneObject", "Scene", "Table", "table_mesh", "build_scene", "camera_pose", "look_at_pose",
           "lights_in_camera", "silhouettes", "Silhouettes", "composite_table", "random_rotation", "make_distractor"]

TABLE_HALF_MM = 1000.0


@dataclass
class SceneObject:
    """One rendered body: its mesh, world pose (4, 4) mm, and obj_id (None unless a target)."""

    key: str
    mesh: Mesh
    world: np.ndarray
    obj_id: int | None = None


@dataclass(frozen=True)
class Table:
    """The table top: the square |x|, |y| <= ``half_mm`` of the plane z = 0, wearing ``texture`` (uint8)."""

    half_mm: float
    texture: np.ndarray


@dataclass
class Scene:
    """A settled scene: targets first in ``objects``, then distractors, then static structure.

    The table is not among ``objects``: :func:`composite_table` adds it to a
    render analytically (a textured plane is one ray-plane intersection).
    """

    objects: list[SceneObject]
    n_targets: int
    table: Table
    look_at: np.ndarray
    azimuth_deg: float
    lights: list[tuple[np.ndarray, float]]
    ambient: float
    background: np.ndarray

    @property
    def targets(self) -> list[SceneObject]:
        return self.objects[: self.n_targets]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation uniformly distributed (a normalised Gaussian quaternion)."""
    from scipy.spatial.transform import Rotation

    q = rng.standard_normal(4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


# --------------------------------------------------------------------------- distractors
def _cylinder(rng: np.random.Generator, radius: float, height: float, textured: bool) -> Mesh:
    h = height / 2
    n = max(2, int(height / 10) + 1)
    pieces = [np.array([[0.0, -h], [radius, -h]]), np.column_stack([np.full(n, radius), np.linspace(-h, h, n)]),
              np.array([[radius, h], [0.0, h]])]
    if textured:
        v, f, uv = lathe(pieces, 40, [(0, 0, 1, 0.2), (0, 0.25, 1, 1), (0, 0.2, 1, 0)])
        return make_mesh(v, f, uv=uv, texture=tx.label((128, 256), rng))
    v, f, _ = lathe(pieces, 40)
    return make_mesh(v, f, tx.random_color(rng))


def _sphere(rng: np.random.Generator, radius: float) -> Mesh:
    a = np.linspace(-np.pi / 2, np.pi / 2, 14)
    v, f, _ = lathe([np.column_stack([radius * np.cos(a), radius * np.sin(a)])], 28)
    return make_mesh(v, f, tx.noise_vertex_colors(v, rng, colors=2, cells=2))


def _cone(rng: np.random.Generator, r0: float, r1: float, height: float) -> Mesh:
    h = height / 2
    pieces = [np.array([[0.0, -h], [r0, -h]]), np.array([[r0, -h], [r1, h]]), np.array([[r1, h], [0.0, h]])]
    v, f, _ = lathe(pieces, 32)
    return make_mesh(v, f, tx.random_color(rng))


def _box(rng: np.random.Generator, size: Sequence[float]) -> Mesh:
    kind = rng.random()
    if kind < 0.4:
        atlas = tx.box_atlas(128, rng)
    elif kind < 0.7:
        atlas = tx.random_surface((256, 384), rng)
    else:
        atlas = tx.box_atlas(64, rng, tx.random_color(rng))
    return textured_box(size, atlas, 3)


def make_distractor(rng: np.random.Generator, ycb_fraction: float) -> Mesh:
    """A random non-target object: a YCB scan or a primitive (box, big box, can, ball, cone)."""
    if rng.random() < ycb_fraction:
        name = str(rng.choice(DISTRACTOR_YCB))
        v, f = ycb_mesh(name, 1500, fast=True)
        v = v * float(rng.uniform(0.8, 1.2))
        return make_mesh(v, f, tx.noise_vertex_colors(v, rng, colors=2, cells=3))
    kind = int(rng.integers(5))
    if kind == 0:
        return _box(rng, rng.uniform(30, 150, 3))
    if kind == 1:  # large planar structure
        return _box(rng, [rng.uniform(150, 300), rng.uniform(150, 300), rng.uniform(80, 250)])
    if kind == 2:
        return _cylinder(rng, float(rng.uniform(20, 70)), float(rng.uniform(30, 200)), rng.random() < 0.6)
    if kind == 3:
        return _sphere(rng, float(rng.uniform(25, 60)))
    return _cone(rng, float(rng.uniform(25, 70)), float(rng.uniform(5, 40)), float(rng.uniform(40, 150)))


# --------------------------------------------------------------------------- structure
def _quad(corners: np.ndarray, texture: np.ndarray, uv_repeat: tuple[float, float] = (1.0, 1.0)) -> Mesh:
    """A textured rectangle from 4 corners (CCW seen from the front), as a 6 x 6 grid."""
    n = 6
    s = np.linspace(0.0, 1.0, n)
    gu, gv = np.meshgrid(s, s)
    c0, c1, _c2, c3 = corners
    p = c0 + gu[..., None] * (c1 - c0) + gv[..., None] * (c3 - c0)
    uv = np.stack([gu * uv_repeat[0], gv * uv_repeat[1]], -1).reshape(-1, 2) % 1.0000001
    r, c = np.mgrid[0 : n - 1, 0 : n - 1]
    a = (r * n + c).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return make_mesh(p.reshape(-1, 3), faces, uv=uv.astype(np.float32), texture=texture)


def table_mesh(table: Table) -> Mesh:
    """The table top as a textured mesh in the world frame (what :func:`composite_table` draws analytically):
    u and v run with world x and y over [-half_mm, half_mm]."""
    h = float(table.half_mm)
    corners = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    return _quad(corners, table.texture)


def _table(rng: np.random.Generator) -> Table:
    return Table(TABLE_HALF_MM, tx.random_surface((1024, 1024), rng))


def _wall(rng: np.random.Generator, azimuth: float, distance: float) -> tuple[Mesh, StaticBox]:
    """A vertical textured wall at ``distance`` mm from the origin towards ``azimuth`` (rad), and its physics box."""
    w = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    side = np.array([-w[1], w[0], 0.0])
    half_w, height = 1300.0, 1400.0
    base = w * distance
    corners = np.array([base + side * half_w, base - side * half_w,
                        base - side * half_w + [0, 0, height], base + side * half_w + [0, 0, height]])
    box = StaticBox(tuple(base * (distance + 50) / distance + [0, 0, height / 2]), (50.0, half_w, height / 2),
                    math.degrees(azimuth))
    return _quad(corners, tx.random_surface((512, 1024), rng)), box


def _bin(rng: np.random.Generator, inner: tuple[float, float], height: float, wall: float = 10.0):
    """Meshes (mm, world placed) and physics boxes of an open bin standing on the table."""
    ix, iy = inner
    color = tx.random_color(rng)
    parts = [((ix + wall, iy + wall, wall / 2), (0.0, 0.0, wall / 2))]  # floor: (half extents, centre)
    parts += [((wall / 2, iy + wall, height / 2), (sx * (ix + wall / 2), 0.0, height / 2)) for sx in (-1, 1)]
    parts += [((ix, wall / 2, height / 2), (0.0, sy * (iy + wall / 2), height / 2)) for sy in (-1, 1)]
    meshes, boxes = [], []
    for half, centre in parts:
        atlas = tx.box_atlas(64, rng, color)
        mesh = textured_box([2 * v for v in half], atlas, 4)
        T = np.eye(4)
        T[:3, 3] = centre
        meshes.append((mesh, T))
        boxes.append(StaticBox(centre, half))
    return meshes, boxes


# --------------------------------------------------------------------------- building
def _choose_targets(profile: Profile, obj_ids: Sequence[int], rng: np.random.Generator) -> list[int]:
    lo, hi = profile.targets
    hi = min(hi, len(obj_ids))
    lo = min(lo, hi)
    chosen = sorted(rng.choice(np.asarray(obj_ids), int(rng.integers(lo, hi + 1)), replace=False).tolist())
    out = []
    for obj_id in chosen:
        out += [int(obj_id)] * int(rng.integers(profile.copies[0], profile.copies[1] + 1))
    return out


def _radius(mesh: Mesh) -> float:
    return float(np.linalg.norm(mesh.vertices, axis=1).max())


def _drop_xy(n: int, rng: np.random.Generator, r_min: float, r_max: float) -> np.ndarray:
    r = np.sqrt(rng.uniform(r_min**2, r_max**2, n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def _structure(profile: Profile, rng: np.random.Generator, azimuth: float):
    """The static structure: bin parts (IC-BIN-like) and walls behind the table, as meshes and physics boxes.

    Walls stand opposite the cameras' side (``azimuth``, rad), so no camera is behind one.
    Returns (structure [(key, mesh, world pose)], static boxes, bin inner half sizes or None).
    """
    structure: list[tuple[str, Mesh, np.ndarray]] = []
    static: list[StaticBox] = []
    inner = None
    if profile.bin:
        inner = (float(rng.uniform(220, 260)), float(rng.uniform(170, 210)))
        bin_meshes, static = _bin(rng, inner, float(rng.uniform(100, 140)))
        structure += [(f"bin{i}", m, T) for i, (m, T) in enumerate(bin_meshes)]
    for k in range(int(rng.integers(profile.walls[0], profile.walls[1] + 1))):
        wall_az = azimuth + math.pi + math.radians(rng.uniform(-40, 40)) + k * math.radians(rng.uniform(60, 100))
        mesh, box = _wall(rng, wall_az, float(rng.uniform(600, 900)))
        structure.append((f"wall{k}", mesh, np.eye(4)))
        static.append(box)
    return structure, static, inner


def _drop_positions(profile: Profile, n_targets: int, n_distractors: int, inner, rng) -> np.ndarray:
    """(N, 2) drop positions (mm): targets near the centre (or in the bin), distractors around them."""
    if inner is not None:
        t_xy = np.column_stack([rng.uniform(-inner[0] + 40, inner[0] - 40, n_targets),
                                rng.uniform(-inner[1] + 40, inner[1] - 40, n_targets)])
        d_xy = _drop_xy(n_distractors, rng, max(inner) + 150, max(inner) + 300)
    else:
        t_xy = _drop_xy(n_targets, rng, 0.0, profile.drop_radius_mm)
        d_xy = _drop_xy(n_distractors, rng, 0.4 * profile.drop_radius_mm, profile.drop_radius_mm + 150)
    return np.concatenate([t_xy, d_xy])


def _drop(bodies: Sequence[Mesh], xy: np.ndarray, static: Sequence[StaticBox], floor: float,
          rng: np.random.Generator) -> list[np.ndarray]:
    """Drop ``bodies`` from random orientations above ``xy`` in random order; their (4, 4) rest poses."""
    order = rng.permutation(len(bodies))  # who lands on top is random
    radii = np.array([_radius(m) for m in bodies])
    z = np.empty(len(bodies))
    z[order] = drop_heights(xy[order], radii[order], floor=floor)
    drops = []
    for i in order:
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [xy[i, 0], xy[i, 1], z[i]]
        drops.append(DropBody(hull_points(bodies[i].vertices), T))
    rest = settle(drops, static)
    poses: list[np.ndarray] = [np.eye(4)] * len(bodies)
    for j, i in enumerate(order):
        poses[i] = rest[j]
    return poses


def _lights(rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
    """One to three lights shining down from random directions (world frame), total intensity about 1.3."""
    n = int(rng.integers(1, 4))
    out = []
    for _ in range(n):
        d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -1.0])
        out.append((d / np.linalg.norm(d), float(rng.uniform(0.35, 0.8)) * 1.3 / n))
    return out


def build_scene(profile: Profile, meshes: Mapping[int, Mesh], rng: np.random.Generator,
                image_size: tuple[int, int]) -> Scene:
    """Choose, drop and settle one scene's objects; pick its walls, lights and background.

    ``image_size`` is (width, height) of the background image.
    """
    target_ids = _choose_targets(profile, sorted(meshes), rng)
    distractors = [make_distractor(rng, profile.ycb_distractors)
                   for _ in range(int(rng.integers(profile.distractors[0], profile.distractors[1] + 1)))]
    bodies = [meshes[i] for i in target_ids] + distractors
    azimuth = float(rng.uniform(0, 2 * np.pi))
    table = _table(rng)
    structure, static, inner = _structure(profile, rng, azimuth)
    xy = _drop_positions(profile, len(target_ids), len(distractors), inner, rng)
    floor = 2 * static[0].half_extents[2] if inner is not None else 0.0
    poses = _drop(bodies, xy, static, floor, rng)
    objects = []
    for i, (mesh, T) in enumerate(zip(bodies, poses)):
        if np.abs(T[:2, 3]).max() > TABLE_HALF_MM - 50 or T[2, 3] < -50:
            continue  # fell off the table
        is_target = i < len(target_ids)
        key = f"obj{target_ids[i]}" if is_target else f"distractor{i}"
        objects.append(SceneObject(key, mesh, T, target_ids[i] if is_target else None))
    n_targets = sum(o.obj_id is not None for o in objects)
    objects += [SceneObject(key, m, T) for key, m, T in structure]
    target_xy = np.array([o.world[:2, 3] for o in objects[:n_targets]]) if n_targets else np.zeros((1, 2))
    lights = _lights(rng)
    w, h = image_size
    return Scene(objects, n_targets, table, np.array([*target_xy.mean(0), 30.0]), math.degrees(azimuth), lights,
                 float(rng.uniform(0.2, 0.45)), tx.random_surface((h, w), rng))


def look_at_pose(eye: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> Pose:
    """World-to-camera pose of an upright camera at ``eye`` looking at ``target`` (mm; z up)."""
    f = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight down
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R_wc = np.column_stack([right, down, f])  # camera axes in the world
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    R_wc = R_wc @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return Pose(R_wc.T, -R_wc.T @ np.asarray(eye, np.float64))


def camera_pose(scene: Scene, profile: Profile, rng: np.random.Generator) -> Pose:
    """A random world-to-camera pose looking near the scene's centre."""
    az = math.radians(scene.azimuth_deg + rng.uniform(-70, 70))
    el = math.radians(rng.uniform(*profile.elevation_deg))
    dist = float(rng.uniform(*profile.distance_mm))
    target = scene.look_at + np.array([rng.normal(0, 30), rng.normal(0, 30), 0.0])
    eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return look_at_pose(eye, target, float(rng.uniform(-8, 8)))


def lights_in_camera(scene: Scene, cam_from_world: Pose) -> list[Light]:
    """The scene's world-frame lights expressed in the camera frame."""
    return [Light(tuple(float(v) for v in cam_from_world.R @ d), i) for d, i in scene.lights]


def _window(v: np.ndarray, camera: CameraIntrinsics) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) pixel window holding the projection of camera points ``v`` (whole image if behind)."""
    w, h = camera.width, camera.height
    if (v[:, 2] <= 1.0).any():
        return 0, 0, w, h
    uv = camera.project(v)
    x0, y0 = (max(0, int(math.floor(c))) for c in uv.min(0))
    return x0, y0, min(w, int(math.ceil(uv[:, 0].max())) + 1), min(h, int(math.ceil(uv[:, 1].max())) + 1)


class Silhouettes:
    """Full projections of posed meshes, ignoring occlusion (BOP's ``mask``, not ``mask_visib``).

    Each mesh gets one ray-casting scene in its own frame (a
    :class:`posekit.render.ModelRaycaster` scene), built on first use and
    kept; rays of a pose are moved into the object frame instead of the mesh
    into the camera frame, so many instances and views of a mesh share it.
    """

    def __init__(self) -> None:
        self._raycaster = ModelRaycaster()  # meshes by id(); it keeps them alive, so an id is never reused

    def _scene(self, mesh: Mesh):
        if id(mesh) not in self._raycaster:
            self._raycaster.add_mesh(id(mesh), mesh)
        return self._raycaster.scene(id(mesh))

    def __call__(self, meshes: Sequence[Mesh], poses: Sequence[Pose], camera: CameraIntrinsics) -> np.ndarray:
        """(K, H, W) bool silhouettes; rays are cast only in each projection's window."""
        from .._open3d import open3d
        from ..render import pixel_rays

        o3d = open3d()
        out = np.zeros((len(meshes), camera.height, camera.width), bool)
        for k, (mesh, pose) in enumerate(zip(meshes, poses)):
            x0, y0, x1, y1 = _window(pose.apply(mesh.vertices), camera)
            if x1 <= x0 or y1 <= y0:
                continue
            rays = pixel_rays(camera, (x0, y0, x1, y1))
            local = np.empty_like(rays)
            R = pose.R.astype(np.float32)
            local[..., :3] = -(R.T @ pose.t).astype(np.float32)
            local[..., 3:] = rays[..., 3:] @ R  # R^T d for each ray, as rows
            hit = self._scene(mesh).cast_rays(o3d.core.Tensor(local))
            out[k, y0:y1, x0:x1] = np.isfinite(hit["t_hit"].numpy())
        return out


def silhouettes(meshes: Sequence[Mesh], poses: Sequence[Pose], camera: CameraIntrinsics) -> np.ndarray:
    """(K, H, W) bool full projections of posed meshes (see :class:`Silhouettes`)."""
    return Silhouettes()(meshes, poses, camera)


def composite_table(out: RenderOutput, table: Table, cam_from_world: Pose, camera: CameraIntrinsics,
                    lights: Sequence[Light], ambient: float, index: int) -> RenderOutput:
    """``out`` with the table added where it is nearer than what was rendered (instance ``index``).

    Shaded as the renderer shades (Lambert with ``lights`` plus ``ambient``);
    the texture is looked up at the nearest texel.
    """
    h, w = camera.height, camera.width
    dx = ((np.arange(w, dtype=np.float64) - camera.cx) / camera.fx)[None, :]  # ray (dx, dy, 1) per pixel
    dy = ((np.arange(h, dtype=np.float64) - camera.cy) / camera.fy)[:, None]
    R, t = cam_from_world.R, cam_from_world.t
    n = R[:, 2]  # the world's up in the camera frame
    denom = (n[0] * dx + n[1] * dy + n[2]).astype(np.float32)  # every term is separable in (row, column)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.abs(denom) > 1e-9, np.float32(n @ t) / denom, np.float32(-1.0))
    # World x and y of the hit: R^T (z d - t), row by row of R^T.
    wx = z * (R[0, 0] * dx + R[1, 0] * dy + R[2, 0]).astype(np.float32) - np.float32(R[:, 0] @ t)
    wy = z * (R[0, 1] * dx + R[1, 1] * dy + R[2, 1]).astype(np.float32) - np.float32(R[:, 1] @ t)
    hit = (z > 0) & (np.abs(wx) <= table.half_mm) & (np.abs(wy) <= table.half_mm)
    hit &= (out.depth == 0) | (z < out.depth)
    if not hit.any():
        return out
    facing = n if (n @ t) < 0 else -n  # normal towards the camera
    light = ambient + sum(lt.intensity * max(0.0, -float(facing @ (np.asarray(lt.direction) /
                                                                   np.linalg.norm(lt.direction))))
                          for lt in lights)
    th, tw = table.texture.shape[:2]
    u = (wx[hit] + table.half_mm) / (2 * table.half_mm)
    v = (wy[hit] + table.half_mm) / (2 * table.half_mm)
    col = np.clip(np.round(u * (tw - 1)), 0, tw - 1).astype(np.intp)
    row = np.clip(np.round((1.0 - v) * (th - 1)), 0, th - 1).astype(np.intp)
    depth, instance, normals = out.depth.copy(), out.instance.copy(), out.normals.copy()
    depth[hit] = z[hit]
    instance[hit] = index
    normals[hit] = facing
    rgb = None
    if out.rgb is not None:
        rgb = out.rgb.copy()
        rgb[hit] = np.clip(table.texture[row, col].astype(np.float32) * light, 0, 255).astype(np.uint8)
    return RenderOutput(depth, instance, normals, rgb)
