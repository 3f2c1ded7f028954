"""A per-object keypoint database: the texture's evidence computed once per object, not once per render.

Rendering the textured model at each candidate symmetric pose and detecting
keypoints in every render costs ~15 ms per render and ~20-30 renders per
hypothesis. Instead, the model is rendered once (in :class:`ViewDatabase.build`)
from viewpoints spread over the sphere; each render's keypoints are kept with
their model point and the direction they were seen from. A hypothesis then
costs one descriptor comparison of its scene keypoints against the database
and, per candidate ``S_j``, a projection: a scene keypoint supports ``pose @ S_j``
when a database keypoint with an agreeing descriptor, seen from about the
direction ``pose @ S_j`` looks at it from, projects onto it.

This ranks every symmetric pose of the list at once (no cells), so the
verifier can render only the few best ones to decide with the full evidence
(``shortlist``), or decide from the database alone (``shortlist`` 0).

A database is cached on disk (``$POSEKIT_CACHE/views``), keyed by the mesh,
its texture, the settings and the OpenCV version: worker processes and later
runs load it instead of rendering it again.
"""
from __future__ import annotations

import functools
import hashlib
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from posekit.fileio import atomic_write, cache_root
from posekit.types import Mesh

from .evidence import Crop, EvidenceScorer
from .features import Features, distances
from .raycast import TexturedRaycaster, compiled_pass, pixel_grid
from .symmetry_search import project

__all__ = ["ViewDatabase", "sphere_directions", "look_at", "cache_file"]

#: Bump when the database's contents change for the same inputs.
_VERSION = 2  # 2: the views rendered by the rasteriser (raycast.TexturedRaycaster), no longer ray cast

_NO_NORMS = np.zeros(0, np.float32)

#: Database keypoints a scene keypoint's typical (median) descriptor distance is taken over.
REFERENCE_COLUMNS = 511


def _support_kernel():
    """The compiled scoring pass (:mod:`._views`), or None (numpy scores)."""
    return compiled_pass("_views", "view_support")


def _spread(n: int, k: int) -> np.ndarray:
    """Up to ``k`` indices of ``range(n)``, evenly spread (all of them when n <= k)."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def cache_file(mesh: Mesh, diameter: float, settings: dict[str, Any]) -> Path:
    """Where the database of ``mesh`` built with ``settings`` (JSON-able) is cached."""
    h = hashlib.sha1()
    for part in (mesh.vertices, mesh.faces, mesh.uv, mesh.texture, mesh.vertex_colors):
        h.update(b"-" if part is None else np.ascontiguousarray(part).tobytes())
    h.update(json.dumps([settings, float(diameter), cv2.__version__, _VERSION], sort_keys=True).encode())
    return cache_root() / "views" / f"{h.hexdigest()[:20]}.npz"


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def look_at(centre: np.ndarray, directions: np.ndarray, distance: float) -> np.ndarray:
    """(n, 4, 4) object-to-camera transforms of cameras at ``centre + distance * d``, looking at ``centre``."""
    d = np.asarray(directions, np.float64)
    z_cam = -d  # the camera's optical axis, in model coordinates
    helper = np.where(np.abs(z_cam[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x_cam = np.cross(helper, z_cam)
    x_cam /= np.linalg.norm(x_cam, axis=1, keepdims=True)
    y_cam = np.cross(z_cam, x_cam)
    R = np.stack([x_cam, y_cam, z_cam], axis=1)  # rows: camera axes in model coordinates (model -> camera)
    eye = np.asarray(centre, np.float64)[None] + distance * d
    T = np.tile(np.eye(4), (len(d), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = -np.einsum("nij,nj->ni", R, eye)
    return T


@dataclass(frozen=True)
class ViewDatabase:
    """Keypoints of the textured model seen from many directions.

    Attributes:
        points: (M, 3) float64 model points (mm) behind the keypoints.
        desc: (M, D) descriptors.
        seen_from: (M, 3) unit vectors, model coordinates: from each point towards the camera that saw it.
        views: how many viewpoints were rendered.
    """

    points: np.ndarray
    desc: np.ndarray | None
    seen_from: np.ndarray
    views: int

    def __len__(self) -> int:
        return len(self.points)

    @functools.cached_property
    def _desc32(self) -> np.ndarray:
        return np.ascontiguousarray(self.desc, np.float32)

    @functools.cached_property
    def _norms(self) -> np.ndarray:
        """(M,) float32 squared norms of the descriptors, as :func:`.features.distances` sums them."""
        return (self._desc32 * self._desc32).sum(1)

    @classmethod
    def cached(cls, raycaster: TexturedRaycaster, scorer: EvidenceScorer, mesh: Mesh, diameter: float, *,
               detector_key: str, views: int, size: int, use_cache: bool = True) -> ViewDatabase:
        """:meth:`build`, or its result from the disk cache (``detector_key`` names the detector's settings)."""
        settings = dict(views=views, size=size, render_blur=scorer.render_blur, border_px=scorer.border_px,
                        support=scorer.support, ambient=raycaster.ambient, detector=detector_key)
        path = cache_file(mesh, diameter, settings)
        if use_cache and path.exists():
            try:
                with np.load(path) as data:
                    desc = data["desc"] if data["desc"].size else None
                    return cls(data["points"], desc, data["seen_from"], int(data["views"]))
            except Exception:  # a stale or truncated cache file: build again
                path.unlink(missing_ok=True)
        db = cls.build(raycaster, scorer, mesh.vertices, diameter, views=views, size=size)
        if use_cache:
            desc = db.desc if db.desc is not None else np.zeros((0, 0), np.float32)
            try:
                atomic_write(path, lambda fh: np.savez(fh, points=db.points, desc=desc, seen_from=db.seen_from,
                                                       views=np.int64(db.views)), binary=True)
            except OSError as exc:  # a read-only or full cache: the run goes on, building it each time
                warnings.warn(f"featurepoint verifier: cannot cache the keypoint database in {path.parent} "
                              f"({exc}); set POSEKIT_CACHE to a writable folder to reuse it", stacklevel=2)
        return db

    @classmethod
    def build(cls, raycaster: TexturedRaycaster, scorer: EvidenceScorer, vertices: np.ndarray, diameter: float, *,
              views: int, size: int) -> ViewDatabase:
        """Render ``views`` viewpoints (the model's diameter ~0.85 ``size`` px across) and keep their keypoints.

        Each view's keypoints are the scorer's (:meth:`EvidenceScorer.render_keypoints`,
        the render composited over mid gray): those whose descriptor support reaches
        the silhouette are dropped, since they see the render's background, which no
        scene shares.
        """
        vertices = np.asarray(vertices, np.float64)
        centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        distance = 3.0 * diameter
        f = 0.85 * size * distance / diameter
        c = (size - 1) / 2.0
        u, v = pixel_grid(0, 0, size, size)
        dirs = sphere_directions(views)
        renders = raycaster.render(f, f, c, c, u, v, look_at(centre, dirs, distance))
        grey = np.full((size, size, 3), 128, np.uint8)
        canvas = Crop((0, 0, size, size), u, v, grey, grey[..., 0], np.ones((size, size), bool))
        pts, desc, seen = [], [], []
        for k in range(views):
            rendered = scorer.render_keypoints(canvas, renders, k)
            if len(rendered.feats) == 0:
                continue
            to_eye = (centre + distance * dirs[k])[None] - rendered.points
            pts.append(rendered.points)
            desc.append(rendered.feats.desc)
            seen.append(to_eye / np.linalg.norm(to_eye, axis=1, keepdims=True))
        if not pts:
            return cls(np.zeros((0, 3)), None, np.zeros((0, 3)), views)
        return cls(np.concatenate(pts), np.concatenate(desc), np.concatenate(seen), views)

    def score(self, scene: Features, scene_img: np.ndarray, pose: np.ndarray, transforms: np.ndarray,
              K: np.ndarray, tol: float, *, ratio: float, binary: bool, nearest: int = 8,
              max_angle_deg: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
        """Evidence for every candidate ``pose @ transforms[j]`` from the scene keypoints.

        Args:
            scene: the scene crop's keypoints; scene_img: (Ns, 2) their image pixels.
            pose: (4, 4) the hypothesis (mm); transforms: (J, 4, 4) symmetry transforms.
            K: (3, 3) camera intrinsics; tol: reprojection tolerance, image pixels.
            ratio: a database keypoint agrees with a scene keypoint when their descriptor
                distance is under ``ratio`` times the scene keypoint's median distance to
                the database (over :data:`REFERENCE_COLUMNS` of its keypoints; weight ``1 - d / (ratio * median)``).
            binary: Hamming descriptors.
            nearest: per scene keypoint, its ``nearest`` closest database descriptors are candidates.
            max_angle_deg: a database keypoint counts only under poses that view it within this
                angle of the direction it was seen from (visibility, and the descriptor's validity).

        Returns:
            (J,) int counts of supporting scene keypoints and (J,) float soft counts (each
            keypoint adds its best ``agreement * (1 - (e / tol)^2)``).
        """
        J = len(transforms)
        hard, soft = np.zeros(J, np.int64), np.zeros(J)
        if len(self) == 0 or len(scene) == 0 or J == 0:
            return hard, soft
        kernel = _support_kernel()
        if kernel is not None:  # the compiled pass, from the descriptors' dot products (:mod:`._views`)
            T = pose[None] @ np.asarray(transforms, np.float64)
            if binary:
                d, na, nb = distances(scene.desc, self.desc, True), _NO_NORMS, _NO_NORMS
            else:
                a = np.asarray(scene.desc, np.float32)
                d, na, nb = a @ self._desc32.T, (a * a).sum(1), self._norms
            return kernel(np.ascontiguousarray(d, np.float32), na, nb, _spread(len(self), REFERENCE_COLUMNS),
                          int(nearest), float(ratio), bool(binary), np.ascontiguousarray(self.points, np.float64),
                          np.ascontiguousarray(self.seen_from, np.float64), np.ascontiguousarray(T),
                          np.ascontiguousarray(scene_img, np.float64), np.ascontiguousarray(K, np.float64),
                          float(tol), float(np.cos(np.radians(max_angle_deg))))
        # Squared L2 keeps the order, so the nearest are found without a square root of every distance.
        d = distances(scene.desc, self.desc, binary, squared=True)  # (Ns, M)
        m = d.shape[1]
        k = min(int(nearest), m)
        nn = np.argpartition(d, k - 1, axis=1)[:, :k] if k < m else np.tile(np.arange(m), (len(d), 1))
        near = np.take_along_axis(d, nn, axis=1)
        # The typical distance: a median over REFERENCE_COLUMNS database keypoints spread over every
        # view, not all of them (a full row's median was a quarter of a hypothesis' database time).
        ref = d[:, _spread(m, REFERENCE_COLUMNS)]
        if not binary:
            near, ref = np.sqrt(near), np.sqrt(ref)
        ref = np.median(ref, axis=1)
        agree = np.clip(1.0 - near / np.maximum(ratio * ref[:, None], 1e-9), 0.0, 1.0)
        si, ki = np.nonzero(agree > 0)
        if len(si) == 0:
            return hard, soft
        db = nn[si, ki]
        X, seen, a = self.points[db], self.seen_from[db], agree[si, ki]
        T = pose[None] @ np.asarray(transforms, np.float64)
        uv, z = project(T, X, K)  # (J, P, 2), (J, P)
        err = np.linalg.norm(uv - scene_img[si][None], axis=-1)
        eye = -np.einsum("jki,jk->ji", T[:, :3, :3], T[:, :3, 3])  # camera centres, model coordinates
        to_eye = eye[:, None] - X[None]
        cos = np.einsum("jpi,pi->jp", to_eye, seen) / np.maximum(np.linalg.norm(to_eye, axis=-1), 1e-9)
        ok = (err < tol) & (z > 0) & (cos >= np.cos(np.radians(max_angle_deg)))
        w = np.where(ok, a[None] * (1.0 - (err / tol) ** 2), 0.0)
        best = np.zeros((J, len(scene)))
        np.maximum.at(best, (np.repeat(np.arange(J), len(si)), np.tile(si, J)), w.reshape(-1))
        return (best > 0).sum(axis=1), best.sum(axis=1)
