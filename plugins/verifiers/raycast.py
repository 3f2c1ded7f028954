"""Batched colour renders of one textured model at many poses, on the CPU.

By default a compiled z-buffer rasterises the mesh on the pixel grid
(:func:`._shade.raster_hits`): per pixel the nearest triangle, the hit's
depth and its perspective-correct barycentric coordinates, which is what a
ray cast through the pixel's centre reports. Without numba, and with
``kernels="cast"`` or ``"numpy"``, open3d casts the rays instead: they move
into the object's frame instead of the mesh into the camera's, in the scene
:class:`posekit.render.ModelRaycaster` builds once per mesh, so one
acceleration structure serves every pose, and the rays of all K poses go
through a single ``cast_rays`` call. Colour comes from the texture (through
per-vertex uvs) or the vertex colours, shaded by a light at the camera plus
ambient.
"""
from __future__ import annotations

import functools
import importlib
from dataclasses import dataclass

import numpy as np

from posekit._open3d import open3d
from posekit.render import ModelRaycaster
from posekit.threads import budget
from posekit.types import Mesh

__all__ = ["TexturedRaycaster", "BatchRender", "pixel_grid"]

_EMPTY2 = np.zeros((1, 2), np.float32)
_EMPTY3 = np.zeros((1, 1, 3), np.float32)


@functools.lru_cache(maxsize=None)
def compiled_pass(module: str, name: str):
    """This package's compiled pass ``name`` of ``module`` (``_shade``, ``_views``: numba, imported only
    when asked for), or None where numba does not import; the callers' numpy paths give the same results."""
    try:
        return getattr(importlib.import_module(f"{__package__}.{module}"), name)
    except Exception:  # noqa: BLE001 - no numba, or no cache folder
        return None


def _shade_kernel():
    """The compiled shading pass (:mod:`._shade`), or None (numpy shades)."""
    return compiled_pass("_shade", "shade")


def _raster_kernel():
    """The compiled rasteriser (:func:`._shade.raster_hits`), or None (the ray cast)."""
    return compiled_pass("_shade", "raster_hits")


def _regular_grid(u: np.ndarray, v: np.ndarray) -> tuple[float, float, float, float, int, int] | None:
    """(u0, v0, su, sv, w, h) when pixel (i, j) of the grid is image point (u0 + su j, v0 + sv i), su and sv
    positive (what :func:`pixel_grid` makes, and what the rasteriser samples); else None."""
    h, w = u.shape
    u0, v0 = float(u[0, 0]), float(v[0, 0])
    su = float(u[0, 1] - u[0, 0]) if w > 1 else 1.0
    sv = float(v[1, 0] - v[0, 0]) if h > 1 else 1.0
    if not (su > 0 and sv > 0):
        return None
    tol = 1e-6 * max(1.0, abs(u0) + su * w, abs(v0) + sv * h)
    if (np.abs(u - (u0 + su * np.arange(w))[None]).max() > tol
            or np.abs(v - (v0 + sv * np.arange(h))[:, None]).max() > tol):
        return None
    return u0, v0, su, sv, w, h


#: Values of :class:`TexturedRaycaster`'s ``kernels``.
KERNELS = ("auto", "cast", "numpy")


@dataclass(frozen=True)
class BatchRender:
    """K renders of one model on the same (h, w) pixel grid.

    Attributes:
        rgb: (K, h, w, 3) uint8 shaded colour, 0 where nothing is hit.
        depth: (K, h, w) float32 camera z in mm, 0 where nothing is hit.
        points: (K, h, w, 3) float32 hit points in model coordinates (mm), 0 where nothing is hit.
    """

    rgb: np.ndarray
    depth: np.ndarray
    points: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(K, h, w) bool: the model covers the pixel."""
        return self.depth > 0


def pixel_grid(x0: int, y0: int, x1: int, y1: int, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Full-image pixel coordinates (u, v), each (h, w) float64, of a window sampled at ``scale``.

    Crop pixel (x, y) of the window ``[x0, x1) x [y0, y1)`` resized by ``scale``
    is centred on image pixel ``(x0 + (x + 0.5) / scale - 0.5, y0 + ...)``.
    """
    w = max(1, int(round((x1 - x0) * scale)))
    h = max(1, int(round((y1 - y0) * scale)))
    sx, sy = (x1 - x0) / w, (y1 - y0) / h
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return x0 + (u + 0.5) * sx - 0.5, y0 + (v + 0.5) * sy - 0.5


class TexturedRaycaster:
    """One textured (or vertex-coloured) mesh, rendered in batches of poses.

    Args:
        mesh: the model (mm); without texture and vertex colours it renders mid gray.
        ambient: light that reaches every surface; the rest comes from the camera's direction.
    """

    def __init__(self, mesh: Mesh, ambient: float = 0.45, kernels: str = "auto") -> None:
        if kernels not in KERNELS:
            raise ValueError(f"kernels must be one of {', '.join(KERNELS)}, got {kernels!r}")
        #: "auto": rasterised and shaded by compiled passes (numba) when it imports, else as "numpy";
        #: "cast": open3d's ray cast, shaded by the compiled pass (the "numpy" renders bit for bit);
        #: "numpy": the ray cast, shaded by numpy. The rasterised renders are the cast's up to float
        #: rounding and the pixel centres that lie on the silhouette's edge.
        self.kernels = kernels
        self._o3d = open3d()
        self._scene = ModelRaycaster({0: mesh}).scene(0)
        self._faces = np.asarray(mesh.faces, np.int64)
        self._uv = None if mesh.uv is None else np.asarray(mesh.uv, np.float32)
        self._texture = None if mesh.texture is None else np.asarray(mesh.texture, np.float32)
        self._colors = None if mesh.vertex_colors is None else np.asarray(mesh.vertex_colors, np.float32)
        self.ambient = float(ambient)
        self._vertices = np.ascontiguousarray(mesh.vertices, np.float32)
        corner = self._vertices[self._faces].astype(np.float64)
        normal = np.cross(corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0])
        #: (M, 3) float32 unit triangle normals (model frame): what the ray cast reports per hit.
        self._face_normals = (normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
                              ).astype(np.float32)

    def render(self, fx: float, fy: float, cx: float, cy: float, u: np.ndarray, v: np.ndarray,
               poses: np.ndarray, max_rays: int = 2_000_000, where: np.ndarray | None = None) -> BatchRender:
        """Render the model at K poses on the pixel grid (u, v).

        Args:
            fx, fy, cx, cy: camera intrinsics (pixels).
            u, v: (h, w) full-image pixel coordinates of the grid (see :func:`pixel_grid`).
            poses: (K, 4, 4) object-to-camera transforms (mm).
            max_rays: rays per ``cast_rays`` call (memory bound); the poses go in chunks.
            where: optional (h, w) bool: cast only these pixels; the others are left empty (no hit),
                for a caller that reads the renders nowhere else.
        """
        poses = np.asarray(poses, np.float64)
        h, w = u.shape
        dirs = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)  # (P, 3)
        sel = slice(None) if where is None else np.flatnonzero(np.asarray(where, bool).reshape(-1))
        dirs = dirs[sel]
        k_all, n = len(poses), len(dirs)
        rgb = np.zeros((k_all, h * w, 3), np.uint8)
        depth = np.zeros((k_all, h * w), np.float32)
        points = np.zeros((k_all, h * w, 3), np.float32)
        chunk = max(1, max_rays // max(1, n))
        shade = _shade_kernel() if self.kernels in ("auto", "cast") else None
        raster = _raster_kernel() if self.kernels == "auto" and shade is not None else None
        if shade is not None and where is None:
            sel = np.arange(h * w)
        grid = _regular_grid(u, v) if raster is not None else None
        if grid is None:  # not a regular grid of pixel centres (pixel_grid's): the rays are cast
            raster = None
        for start in range(0, k_all if n else 0, chunk):
            sl = slice(start, min(k_all, start + chunk))
            if raster is not None:
                self._raster_compiled(raster, shade, (fx, fy, cx, cy), grid, dirs, poses[sl], sel,
                                      rgb[sl], depth[sl], points[sl])
            elif shade is not None:
                self._cast_compiled(shade, dirs, poses[sl], sel, rgb[sl], depth[sl], points[sl])
            else:
                rgb[sl, sel], depth[sl, sel], points[sl, sel] = self._cast(dirs, poses[sl])
        return BatchRender(rgb.reshape(k_all, h, w, 3), depth.reshape(k_all, h, w), points.reshape(k_all, h, w, 3))

    def _cast(self, dirs: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        origins, local, hit = self._rays(dirs, poses)
        t_hit = hit["t_hit"].numpy()
        ok = np.isfinite(t_hit)
        depth = np.where(ok, t_hit, 0.0).astype(np.float32)
        pts = np.where(ok[..., None], origins[:, None] + depth[..., None] * local, 0.0).astype(np.float32)
        rgb = np.zeros(ok.shape + (3,), np.uint8)
        if ok.any():
            n_local = hit["primitive_normals"].numpy()[ok]
            facing = np.abs(np.einsum("ni,ni->n", n_local, local[ok]))
            facing /= np.maximum(np.linalg.norm(local[ok], axis=1) * np.linalg.norm(n_local, axis=1), 1e-12)
            albedo = self._albedo(hit["primitive_ids"].numpy()[ok].astype(np.int64), hit["primitive_uvs"].numpy()[ok])
            light = self.ambient + (1.0 - self.ambient) * facing
            rgb[ok] = np.clip(albedo * light[:, None], 0, 255).astype(np.uint8)
        return rgb, depth, pts

    @staticmethod
    def _model_frame(dirs: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model-frame ray origins (K, 3) and directions (K, P, 3), float64."""
        R, t = poses[:, :3, :3], poses[:, :3, 3]
        origins = -np.einsum("kji,kj->ki", R, t)  # R^T (0 - t)
        local = np.matmul(dirs[None], R)  # rows R^T d: z = 1 in the camera, so t_hit = depth (BLAS, not einsum)
        return origins, local

    def _rays(self, dirs: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
        """:meth:`_model_frame`'s origins and directions, and the cast's results."""
        origins, local = self._model_frame(dirs, poses)
        rays = np.concatenate([np.broadcast_to(origins[:, None], local.shape), local], axis=-1)
        hit = self._scene.cast_rays(self._o3d.core.Tensor(np.ascontiguousarray(rays, np.float32)), nthreads=budget())
        return origins, local, hit

    def _cast_compiled(self, shade, dirs, poses, sel, rgb, depth, points) -> None:
        """:meth:`_cast`'s renders written into ``rgb``/``depth``/``points`` at pixels ``sel``, shaded in one
        compiled pass (the numpy path's values, bit for bit)."""
        origins, local, hit = self._rays(dirs, poses)
        mode, texture, uv, colors = self._shading_mode()
        shade(hit["t_hit"].numpy(), hit["primitive_normals"].numpy(), hit["primitive_ids"].numpy(),
              hit["primitive_uvs"].numpy(), local, origins, np.asarray(sel, np.int64), self._faces, uv, texture,
              colors, mode, self.ambient, rgb, depth, points)

    def _raster_compiled(self, raster, shade, intrinsics, grid, dirs, poses, sel, rgb, depth, points) -> None:
        """:meth:`_cast_compiled` with the hits rasterised (:func:`._shade.raster_hits`) instead of ray cast;
        a pose with a vertex behind the camera plane is ray cast."""
        R, t = poses[:, :3, :3], poses[:, :3, 3]
        sel = np.asarray(sel, np.int64)
        t_hit, normals, prim, bary, ok = raster(self._vertices, self._faces, self._face_normals,
                                                np.ascontiguousarray(R), np.ascontiguousarray(t),
                                                *map(float, intrinsics), *grid, sel)
        origins, local = self._model_frame(dirs, poses)
        mode, texture, uv, colors = self._shading_mode()
        shade(t_hit, normals, prim, bary, local, origins, sel, self._faces, uv, texture, colors, mode, self.ambient,
              rgb, depth, points)
        for k in np.flatnonzero(~ok):  # behind the camera plane: the ray cast
            self._cast_compiled(shade, dirs, poses[k:k + 1], sel, rgb[k:k + 1], depth[k:k + 1], points[k:k + 1])

    def _shading_mode(self):
        if self._texture is not None:
            return 0, self._texture, self._uv, _EMPTY2
        if self._colors is not None:
            return 1, _EMPTY3, _EMPTY2, self._colors
        return 2, _EMPTY3, _EMPTY2, _EMPTY2

    def _albedo(self, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(n, 3) float32 colours 0..255 at hits on triangles ``prim`` with barycentric (b1, b2)."""
        weights = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)[:, :, None]
        corners = self._faces[prim]
        if self._texture is not None:
            uv = (self._uv[corners] * weights).sum(1)
            th, tw = self._texture.shape[:2]
            col = np.clip(np.round(uv[:, 0] * (tw - 1)), 0, tw - 1).astype(np.int64)
            row = np.clip(np.round((1.0 - uv[:, 1]) * (th - 1)), 0, th - 1).astype(np.int64)
            return self._texture[row, col]
        if self._colors is not None:
            return (self._colors[corners] * weights).sum(1)
        return np.full((len(prim), 3), 153.0, np.float32)
