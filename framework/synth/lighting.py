"""Random lighting of rendered surfaces: coloured lights, highlights, self-shadows, ambient occlusion.

open3d's raycaster gives each pixel its surface point, normal and albedo; :func:`shade`
lights them as a physically plausible (not physically based) renderer would: a few
directional lights of random colour temperature, Lambertian diffuse plus Blinn-Phong
highlights of a random material, shadows and ambient occlusion found by casting rays
against the posed meshes. It is what makes cut-and-paste crops
(:func:`posekit.training.cutpaste.render_crops`) and the train_pbr renders of
``posekit synth --models`` look less flat. A path tracer (mitsuba 3's ``scalar_rgb``)
was measured as the alternative and costs about 8x more per crop at 16 samples per
pixel, with visible noise.
"""
from __future__ import annotations

import numpy as np

__all__ = ["shade", "light_colour"]


#: Colour of a light at a few colour temperatures (K): linear RGB gains, green 1 at 6500 K.
_KELVIN = np.array([2700, 4000, 5500, 6500, 8000], np.float32)
_KELVIN_RGB = np.array([[1.0, 0.72, 0.45], [1.0, 0.85, 0.70], [1.0, 0.95, 0.90], [1.0, 1.0, 1.0],
                        [0.88, 0.93, 1.0]], np.float32)


def light_colour(kelvin: float) -> np.ndarray:
    """(3,) RGB gains of a light of colour temperature ``kelvin``, interpolated in :data:`_KELVIN`."""
    return np.array([np.interp(kelvin, _KELVIN, _KELVIN_RGB[:, c]) for c in range(3)], np.float32)


def _hemisphere(normals: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """(N, k, 3) random unit directions on the side of each of the (N, 3) ``normals``."""
    d = rng.normal(size=(len(normals), k, 3)).astype(np.float32)
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    flip = (d * normals[:, None]).sum(-1, keepdims=True) < 0
    return np.where(flip, -d, d)


def shade(albedo: np.ndarray, points: np.ndarray, normals: np.ndarray, mesh, rng: np.random.Generator,
          reach_mm: float, ao_rays: int = 8) -> np.ndarray:
    """Random lights and material for the K visible surface points of one posed object.

    1-3 directional lights from the camera's side, each of random intensity and colour
    temperature (2700-8000 K), Lambertian plus Blinn-Phong highlights of random
    strength and sharpness; shadows cast by the object on itself (a ray to each light)
    and ambient occlusion (``ao_rays`` rays within ``reach_mm``), both by raycasting
    the posed mesh with open3d.

    Args:
        albedo: (K, 3) float32 surface colours in [0, 1].
        points: (K, 3) float32 surface points in the camera frame (mm).
        normals: (K, 3) float32 unit normals facing the camera.
        mesh: (vertices (V, 3), faces (F, 3)) of the object posed in the camera frame.
        rng: draws the lights and the material.
        reach_mm: how far ambient-occlusion rays look (a fraction of the object's size).

    Returns:
        (K, 3) uint8 colours.
    """
    from .._open3d import open3d

    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh[0], np.float32)),
                        o3d.core.Tensor(np.asarray(mesh[1], np.uint32)))
    start = points + normals * (1e-3 * reach_mm + 1e-2)  # off the surface, so a ray does not hit its own triangle

    def blocked(dirs: np.ndarray, reach: float) -> np.ndarray:
        origins = np.broadcast_to(start[:, None], dirs.shape).reshape(-1, 3)
        rays = np.concatenate([origins, dirs.reshape(-1, 3)], 1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(dirs.shape[:2])
        return t < reach

    occlusion = blocked(_hemisphere(normals, ao_rays, rng), reach_mm).mean(1) if ao_rays else np.zeros(len(points))
    view = -points / np.maximum(np.linalg.norm(points, axis=1, keepdims=True), 1e-9)
    ambient = float(rng.uniform(0.15, 0.4)) * (1.0 - 0.8 * occlusion)[:, None] * light_colour(rng.uniform(4000, 8000))
    strength, sharpness = float(rng.uniform(0.0, 0.6)), float(np.exp(rng.uniform(np.log(6), np.log(150))))
    diffuse = np.zeros_like(albedo)
    specular = np.zeros_like(albedo)
    n_lights = int(rng.integers(1, 4))
    for _ in range(n_lights):
        to_light = rng.normal(size=3) + (0.0, 0.0, -1.5)  # from the camera's side of the object
        to_light = (to_light / np.linalg.norm(to_light)).astype(np.float32)
        colour = light_colour(rng.uniform(2700, 8000)) * float(rng.uniform(0.4, 1.0)) / np.sqrt(n_lights)
        lit = ~blocked(np.broadcast_to(to_light, (len(points), 1, 3)), np.inf)[:, 0]
        cos = np.clip(normals @ to_light, 0.0, None) * lit
        half = view + to_light
        half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-9)
        spec = np.clip((normals * half).sum(1), 0.0, None) ** sharpness * (cos > 0)
        diffuse += cos[:, None] * colour
        specular += (strength * spec)[:, None] * colour
    rgb = albedo * (ambient + diffuse) + specular
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
