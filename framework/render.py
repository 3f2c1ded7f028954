"""Headless CPU rendering with open3d's RaycastingScene.

One ray cast per frame gives depth, per-pixel instance index, normals and the
barycentric coordinates from which colour is interpolated (vertex colours or
a texture through per-vertex uvs), shaded by simple directional lights. No
GPU, display or OpenGL context is needed.
"""
from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ._open3d import open3d
from .geometry import closed, enclosed_volume
from .threads import budget
from .types import CameraIntrinsics, Mesh, Pose

__all__ = ["Light", "RenderOutput", "Renderer", "ModelRaycaster", "render_depth", "pixel_rays", "projected_window",
           "hull_vertices", "closed_outward"]

_INVALID = np.uint32(0xFFFFFFFF)


@dataclass(frozen=True)
class Light:
    """A directional light: ``direction`` it shines along (camera frame), intensity."""

    direction: tuple[float, float, float] = (0.3, 0.5, 1.0)
    intensity: float = 0.7


@dataclass(frozen=True)
class RenderOutput:
    """What one cast gives, all (H, W, ...) in the camera's image.

    Attributes:
        depth: float32 z in mm, 0 where no object is hit.
        instance: int32 index into the rendered object list, -1 where nothing is hit.
        normals: float32 unit normals in the camera frame, facing the camera; 0 where empty.
        rgb: uint8 shaded colour (background where empty), or None if colour was not asked for.
    """

    depth: np.ndarray
    instance: np.ndarray
    normals: np.ndarray
    rgb: np.ndarray | None = None

    def mask(self, index: int) -> np.ndarray:
        """(H, W) bool visible mask of object ``index``."""
        return self.instance == index


def pixel_rays(camera: CameraIntrinsics, roi: tuple[int, int, int, int] | None = None, step: int = 1) -> np.ndarray:
    """(h, w, 6) float32 rays through pixel centres: origin 0, direction with z = 1.

    With z = 1, a hit's ray parameter equals its depth. ``roi`` = (x0, y0, x1, y1),
    exclusive ends, restricts the rays to a window; ``step`` > 1 takes every
    step-th pixel of it in each direction (pixels x0, x0 + step, ...).
    """
    x0, y0, x1, y1 = roi if roi is not None else (0, 0, camera.width, camera.height)
    v, u = np.mgrid[y0:y1:step, x0:x1:step].astype(np.float32)
    rays = np.zeros(u.shape + (6,), np.float32)
    rays[..., 3] = (u - camera.cx) / camera.fx
    rays[..., 4] = (v - camera.cy) / camera.fy
    rays[..., 5] = 1.0
    return rays


@dataclass
class _Prepared:
    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (M, 3) uint32
    colors: np.ndarray | None  # (N, 3) float32 in [0, 1]
    uv: np.ndarray | None
    texture: np.ndarray | None  # (h, w, 3) float32 in [0, 1]
    extras: dict = field(default_factory=dict)


class Renderer:
    """Renders posed meshes; meshes are registered once under a key (e.g. obj_id)."""

    def __init__(self, meshes: Mapping[Hashable, Mesh] | None = None) -> None:
        self._meshes: dict[Hashable, _Prepared] = {}
        for key, mesh in (meshes or {}).items():
            self.add_mesh(key, mesh)

    def add_mesh(self, key: Hashable, mesh: Mesh) -> None:
        colors = None if mesh.vertex_colors is None else mesh.vertex_colors.astype(np.float32) / 255.0
        texture = None if mesh.texture is None else mesh.texture.astype(np.float32) / 255.0
        self._meshes[key] = _Prepared(
            mesh.vertices.astype(np.float64), mesh.faces.astype(np.uint32), colors, mesh.uv, texture
        )

    def __contains__(self, key: Hashable) -> bool:
        return key in self._meshes

    def render(
        self,
        camera: CameraIntrinsics,
        objects: Sequence[tuple[Hashable, Pose]],
        *,
        colour: bool = True,
        lights: Sequence[Light] = (Light(),),
        ambient: float = 0.35,
        background: np.ndarray | None = None,
        roi: tuple[int, int, int, int] | None = None,
    ) -> RenderOutput:
        """Render ``objects`` ((key, pose) pairs) seen by ``camera``.

        Args:
            colour: also shade colour (vertex colours, texture, or mid gray).
            lights: directional lights for Lambertian shading, plus ``ambient``.
            background: (H, W, 3) uint8 image behind the objects (black if None).
            roi: (x0, y0, x1, y1) window to cast rays in; outputs keep full size.
        """
        o3d = open3d()
        h, w = camera.height, camera.width
        depth = np.zeros((h, w), np.float32)
        instance = np.full((h, w), -1, np.int32)
        normals = np.zeros((h, w, 3), np.float32)
        rgb = None
        if colour:
            rgb = np.zeros((h, w, 3), np.uint8) if background is None else np.array(background, np.uint8)
        if not objects:
            return RenderOutput(depth, instance, normals, rgb)
        scene = o3d.t.geometry.RaycastingScene()
        for key, pose in objects:
            prep = self._meshes[key]
            verts = (prep.vertices @ pose.R.T + pose.t).astype(np.float32)
            scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(prep.faces))
        x0, y0, x1, y1 = roi if roi is not None else (0, 0, w, h)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        if x1 <= x0 or y1 <= y0:
            return RenderOutput(depth, instance, normals, rgb)
        rays = pixel_rays(camera, (x0, y0, x1, y1))
        hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=budget())
        t = hit["t_hit"].numpy()
        geom = hit["geometry_ids"].numpy()
        ok = np.isfinite(t) & (geom != _INVALID)
        win = (slice(y0, y1), slice(x0, x1))
        depth[win] = np.where(ok, t, 0.0)
        instance[win] = np.where(ok, geom.astype(np.int64), -1)
        n = hit["primitive_normals"].numpy()
        facing = (n * rays[..., 3:]).sum(-1, keepdims=True) > 0
        n = np.where(facing, -n, n)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        normals[win] = np.where(ok[..., None], n, 0.0)
        if colour:
            sub = rgb[win]
            shaded = self._shade(objects, geom, hit["primitive_ids"].numpy(), hit["primitive_uvs"].numpy(),
                                 ok, n, rays[..., 3:], lights, ambient)
            sub[ok] = shaded
            rgb[win] = sub
        return RenderOutput(depth, instance, normals, rgb)

    def _shade(self, objects, geom, prim, bary, ok, n, dirs, lights, ambient) -> np.ndarray:
        """(K, 3) uint8 colours of the K hit pixels."""
        albedo = np.full((int(ok.sum()), 3), 0.6, np.float32)
        g, p, b = geom[ok].astype(np.int64), prim[ok].astype(np.int64), bary[ok]
        weights = np.stack([1.0 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]], axis=1).astype(np.float32)
        for index, (key, _pose) in enumerate(objects):
            sel = g == index
            if not sel.any():
                continue
            prep = self._meshes[key]
            corners = prep.faces[p[sel]].astype(np.int64)  # (k, 3) vertex ids
            wts = weights[sel][:, :, None]
            if prep.texture is not None:
                uv = (prep.uv[corners] * wts).sum(1)
                th, tw = prep.texture.shape[:2]
                col = np.clip(np.round(uv[:, 0] * (tw - 1)), 0, tw - 1).astype(np.int64)
                row = np.clip(np.round((1.0 - uv[:, 1]) * (th - 1)), 0, th - 1).astype(np.int64)
                albedo[sel] = prep.texture[row, col]
            elif prep.colors is not None:
                albedo[sel] = (prep.colors[corners] * wts).sum(1)
        normal = n[ok]
        light = np.full(len(normal), ambient, np.float32)
        for lt in lights:
            d = np.asarray(lt.direction, np.float32)
            d = d / np.linalg.norm(d)
            light += lt.intensity * np.clip(-(normal @ d), 0.0, None)
        return np.clip(albedo * light[:, None] * 255.0, 0, 255).astype(np.uint8)


def render_depth(mesh: Mesh, pose: Pose, camera: CameraIntrinsics,
                 roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """(H, W) float32 depth in mm of one mesh at ``pose`` (0 = background)."""
    return Renderer({0: mesh}).render(camera, [(0, pose)], colour=False, roi=roi).depth


Window = tuple[int, int, int, int]


def hull_vertices(vertices: np.ndarray) -> np.ndarray:
    """The vertices on the convex hull of ``vertices`` (all of them if the hull is degenerate).

    :func:`projected_window` of the hull's vertices is the window of all of them: depth is linear
    and each image coordinate x/z, y/z linear-fractional in a point, so over the hull their extremes
    are at its vertices. A mesh of thousands of vertices has tens to hundreds on its hull.
    """
    v = np.asarray(vertices, np.float64)
    if len(v) < 5:
        return v
    try:
        from scipy.spatial import ConvexHull, QhullError

        return v[np.sort(ConvexHull(v).vertices)]
    except (QhullError, ValueError):  # flat or degenerate: no 3-D hull
        return v


def closed_outward(vertices: np.ndarray, faces: np.ndarray, rel: float = 1e-6) -> bool:
    """Whether a mesh bounds solids with its faces wound outward, so that from outside only front faces are seen.

    It must be :func:`closed`, and the volume its faces enclose positive. Several closed parts,
    overlapping or not, pass. A ray from outside first meets such a surface on a face turned
    towards it, so a renderer may skip the faces turned away (back-face culling) and still see
    what a ray cast sees.
    """
    return closed(vertices, faces, rel) and enclosed_volume(vertices, faces) > 0


def projected_window(vertices: np.ndarray, pose: Pose, camera: CameraIntrinsics) -> Window | None:
    """(x0, y0, x1, y1), exclusive ends, of the pixels a posed model can cover; None if none.

    Every projected triangle lies in the box of the projected vertices; a model
    reaching behind the camera gets the whole image. :func:`hull_vertices` of the
    mesh give the same window, faster.
    """
    pts = np.asarray(vertices, np.float64) @ pose.R.T + pose.t
    if (pts[:, 2] <= 1e-6).any():
        return (0, 0, camera.width, camera.height) if (pts[:, 2] > 1e-6).any() else None
    uv = camera.project(pts)
    x0, y0 = np.floor(uv.min(axis=0)).astype(int)
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(camera.width, x1), min(camera.height, y1)
    if x1 <= x0 or y1 <= y0:
        return None
    return (int(x0), int(y0), int(x1), int(y1))


class ModelRaycaster:
    """Depth of one posed model at a time, with one prebuilt scene per mesh.

    The rays move into the object's frame (``R^T (d - t)``) instead of the mesh
    into the camera's, so each mesh's acceleration structure is built once:
    several times faster than :class:`Renderer` for the many small renders that
    evaluation and hypothesis scoring need.
    """

    def __init__(self, meshes: Mapping[Hashable, Mesh] | None = None) -> None:
        self._meshes: dict[Hashable, Mesh] = dict(meshes or {})
        self._scenes: dict[Hashable, object] = {}
        self._hulls: dict[Hashable, np.ndarray] = {}
        self._closed: dict[Hashable, bool] = {}
        self.renders = 0

    def add_mesh(self, key: Hashable, mesh: Mesh) -> None:
        self._meshes[key] = mesh
        self._scenes.pop(key, None)
        self._hulls.pop(key, None)
        self._closed.pop(key, None)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._meshes

    def vertices(self, key: Hashable) -> np.ndarray:
        return self._meshes[key].vertices

    def faces(self, key: Hashable) -> np.ndarray:
        return self._meshes[key].faces

    def closed(self, key: Hashable) -> bool:
        """:func:`closed_outward` of ``key``'s mesh (checked once): whether a rasteriser may cull its back faces."""
        found = self._closed.get(key)
        if found is None:
            mesh = self._meshes[key]
            found = self._closed[key] = closed_outward(mesh.vertices, mesh.faces)
        return found

    def warm(self, key: Hashable) -> None:
        """Build ``key``'s acceleration structure, hull and closedness now (and import open3d), not at the first
        render."""
        self.scene(key)
        self.hull(key)
        self.closed(key)

    def scene(self, key: Hashable):
        """The open3d ``RaycastingScene`` of ``key``'s mesh in its own frame (mm), built once and kept.

        Cast rays moved into the object's frame (origin ``-R^T t``, direction
        ``R^T d``) to render the model at pose (R, t).
        """
        if key not in self._scenes:
            o3d = open3d()
            mesh = self._meshes[key]
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                                o3d.core.Tensor(np.ascontiguousarray(mesh.faces, np.uint32)))
            self._scenes[key] = scene
        return self._scenes[key]

    def window(self, key: Hashable, pose: Pose, camera: CameraIntrinsics) -> Window | None:
        return projected_window(self.hull(key), pose, camera)

    def hull(self, key: Hashable) -> np.ndarray:
        """(V, 3) float64 vertices of ``key``'s convex hull (made once): they give :meth:`window`."""
        hull = self._hulls.get(key)
        if hull is None:
            hull = self._hulls[key] = hull_vertices(self._meshes[key].vertices)
        return hull

    def depth(self, key: Hashable, pose: Pose, camera: CameraIntrinsics, window: Window | None = None) -> np.ndarray:
        """(h, w) float32 depth in mm (0 = background) of the model at ``pose`` inside ``window``.

        Same rays as :func:`pixel_rays`; the full image when ``window`` is None.
        """
        o3d = open3d()
        rays = pixel_rays(camera, window)
        R = np.asarray(pose.R, np.float64)
        rays[..., :3] = (-(R.T @ pose.t)).astype(np.float32)
        rays[..., 3:] = rays[..., 3:] @ R.astype(np.float32)  # rows d -> R^T d
        t_hit = self.scene(key).cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)), nthreads=budget())["t_hit"].numpy()
        self.renders += 1
        return np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)

    def cast(self, key: Hashable, rays: np.ndarray, renders: int = 1) -> np.ndarray:
        """(N,) float32 ray parameters (inf: a miss) of ``key``'s mesh for (N, 6) float32 rays already in its
        frame (see :meth:`scene`); ``renders`` poses' worth, counted in :attr:`renders`."""
        t_hit = self.scene(key).cast_rays(open3d().core.Tensor(np.ascontiguousarray(rays, np.float32)),
                                          nthreads=budget())["t_hit"].numpy()
        self.renders += renders
        return t_hit

    def depth_many(self, key: Hashable, poses: Sequence[Pose], camera: CameraIntrinsics,
                   windows: Sequence[Window], step: int | Sequence[int] = 1) -> list[np.ndarray]:
        """:meth:`depth` of several poses in one ray cast, each in its window, every ``step``-th pixel.

        Returns one (ceil(h / step), ceil(w / step)) float32 depth array (mm, 0 = background)
        per pose: pixels (x0 + step * i, y0 + step * j) of its window. ``step`` may be one per pose.
        """
        steps = [int(step)] * len(poses) if isinstance(step, (int, np.integer)) else [int(s) for s in step]
        parts = []
        for pose, win, st in zip(poses, windows, steps):
            rays = pixel_rays(camera, win, st)
            R = np.asarray(pose.R, np.float64)
            rays[..., :3] = (-(R.T @ pose.t)).astype(np.float32)
            rays[..., 3:] = rays[..., 3:] @ R.astype(np.float32)
            parts.append(rays)
        if not parts:
            return []
        t_hit = self.cast(key, np.concatenate([r.reshape(-1, 6) for r in parts]), len(parts))
        t_hit = np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)
        out, at = [], 0
        for r in parts:
            n = r.shape[0] * r.shape[1]
            out.append(t_hit[at:at + n].reshape(r.shape[:2]))
            at += n
        return out
