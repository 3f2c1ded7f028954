"""Path-traced colour images of synthetic scenes (mitsuba 3), for a second look at the same scenes.

posekit's own renderer (:mod:`posekit.render`) raycasts and shades each pixel by
Lambert's law with directional lights: crisp, flat, no shadows between objects
and no light bounced between them. The detectors' training crops are shaded by
:mod:`posekit.synth.lighting`, which adds highlights, shadows and ambient
occlusion but is still one look. A detector tested only on that look says
little about another. :func:`pathtrace` renders the same posed meshes, table and
lights with mitsuba 3's path tracer (``scalar_rgb``, Monte Carlo, on the CPU):
soft shadows cast on the table and on other objects, light bounced between
surfaces, glossy highlights of a dielectric coat of random roughness on most objects, the
pixel filter's soft edges and the sampling noise. ``posekit synth --renderer
pathtrace`` writes it in place of the raycast colour; the depth, the masks and
the poses stay those of the raycast, so the same seed gives the same scenes
and ground truth with either look, and a detector can be scored on both.

mitsuba is an optional dependency (``pip install 'posekit[pathtrace]'``, BSD-3).
"""
from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PosekitError
from ..types import CameraIntrinsics, Mesh, Pose

__all__ = ["PathTraceSettings", "available", "check_camera", "check_ready", "pathtrace"]

_GAMMA = 2.2  # posekit's colours are display values; the path tracer works in linear light
_MISSING = "path tracing needs mitsuba 3: pip install 'posekit[pathtrace]' (or pip install mitsuba)"


@dataclass(frozen=True)
class PathTraceSettings:
    """How :func:`pathtrace` renders.

    Attributes:
        spp: samples per pixel (noise falls as 1 / sqrt(spp); time grows with it).
        max_depth: longest light path (2: direct light only; 3: one bounce between surfaces).
        gloss: probability that an object gets a glossy coat (mitsuba's principled BSDF) instead of a matte surface.
        threads: mitsuba's render threads (0: every core).
    """

    spp: int = 32
    max_depth: int = 3
    gloss: float = 0.7
    threads: int = 0

    def __post_init__(self) -> None:
        if self.spp < 1:
            raise ValueError(f"spp={self.spp}: at least 1 sample per pixel")
        if self.max_depth < 2:
            raise ValueError(f"max_depth={self.max_depth}: at least 2 (direct light)")
        if not 0.0 <= self.gloss <= 1.0:
            raise ValueError(f"gloss={self.gloss} is not a probability in [0, 1]")
        if self.threads < 0:
            raise ValueError(f"threads={self.threads}: 0 (every core) or more")


def available() -> bool:
    """Whether mitsuba 3 imports here."""
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return False
    return True


def check_camera(camera: CameraIntrinsics) -> float:
    """The focal length mitsuba's square-pixel camera uses for ``camera``: the mean of fx and fy.

    Raises unless that moves the pixels at the image's edges by at most a pixel
    (BOP's LM / LM-O camera, fx 572.4 and fy 573.6 at 640x480: 0.34 px at the sides,
    0.25 px at the top and bottom).
    """
    f = 0.5 * (camera.fx + camera.fy)
    shift = max(0.5 * camera.width * abs(1.0 - f / camera.fx), 0.5 * camera.height * abs(1.0 - f / camera.fy))
    if shift > 1.0:
        raise PosekitError(f"path tracing needs (nearly) square pixels: fx={camera.fx}, fy={camera.fy} would move "
                           f"the pixels at the image's edges by {shift:.1f} px (at most 1)")
    return f


def check_ready(camera: CameraIntrinsics) -> None:
    """Raise before any work when :func:`pathtrace` cannot render for ``camera`` (mitsuba missing,
    pixels too far from square)."""
    if not available():
        raise PosekitError(_MISSING)
    check_camera(camera)


def _mitsuba():
    try:
        import mitsuba as mi
    except ImportError as exc:
        raise PosekitError(_MISSING) from exc
    if mi.variant() is None:
        mi.set_variant("scalar_rgb")  # the CPU variant that needs no LLVM
        mi.set_log_level(mi.LogLevel.Error)
    return mi


def _linear(rgb_uint8: np.ndarray) -> np.ndarray:
    return (np.asarray(rgb_uint8, np.float32) / 255.0) ** _GAMMA


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None, uv: np.ndarray | None,
               colours: np.ndarray | None) -> None:
    """A binary little-endian PLY mitsuba reads (positions, optional normals, u/v and colours).

    Not :func:`posekit.datasets.ply.write_ply`: that writes BOP's uchar display colours and the
    texture as a file beside it; mitsuba takes the colours as linear floats and the texture as a bitmap.
    """
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if uv is not None:
        fields += [("u", "<f4"), ("v", "<f4")]
    if colours is not None:  # linear floats in [0, 1] (mitsuba keeps a PLY's colour values as they are)
        fields += [("r", "<f4"), ("g", "<f4"), ("b", "<f4")]
    vert = np.empty(len(vertices), dtype=fields)
    vert["x"], vert["y"], vert["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    if normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = normals[:, 0], normals[:, 1], normals[:, 2]
    if uv is not None:
        vert["u"], vert["v"] = uv[:, 0], uv[:, 1]
    if colours is not None:
        lin = _linear(colours)
        vert["r"], vert["g"], vert["b"] = lin[:, 0], lin[:, 1], lin[:, 2]
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, faces
    props = "".join(f"property float {n}\n" for n, _ in fields)
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\n{props}"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def _material(mi, mesh: Mesh, rng: np.random.Generator, gloss: float) -> dict:
    if mesh.texture is not None and mesh.uv is not None:
        # posekit's v points up the texture (as PLY files have it); mitsuba's row 0 is at v = 0.
        albedo = {"type": "bitmap", "bitmap": mi.Bitmap(_linear(mesh.texture[::-1])), "raw": True,
                  "filter_type": "bilinear", "wrap_mode": "repeat"}
    elif mesh.vertex_colors is not None:
        albedo = {"type": "mesh_attribute", "name": "vertex_color"}
    else:
        albedo = {"type": "rgb", "value": [_linear(np.array([128]))[0]] * 3}
    glossy, roughness = rng.random() < gloss, float(rng.uniform(0.15, 0.6))
    if not glossy:
        surface = {"type": "diffuse", "reflectance": albedo}
    else:  # a dielectric coat (about 4 % reflectance head-on, more at grazing angles) over the colour
        surface = {"type": "principled", "base_color": albedo, "roughness": roughness, "specular": 0.5}
    return {"type": "twosided", "bsdf": surface}  # meshes whose faces wind either way look the same


def pathtrace(
    meshes: Sequence[Mesh],
    poses: Sequence[Pose],
    camera: CameraIntrinsics,
    lights: Sequence,
    ambient: float,
    background: np.ndarray | None = None,
    *,
    settings: PathTraceSettings = PathTraceSettings(),
    seed: int = 0,
    mean_brightness: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The (H, W, 3) uint8 colour image of ``meshes`` at ``poses`` (object to camera, mm) and its (H, W) coverage.

    ``lights``: directional lights in the camera frame (``direction`` they shine along,
    ``intensity``: a surface facing one has colour albedo x intensity, as in
    :class:`posekit.render.Renderer`); ``ambient`` is uniform light from every direction
    (blocked where surfaces hide the sky, so corners and contacts darken). Where no surface
    is hit the image shows ``background`` (H, W, 3) uint8 (black if None), blended by the
    coverage at edges. The image is developed as a camera's: linear light, then display
    gamma 1/2.2; ``mean_brightness`` (0-255) sets the exposure so that the image's mean
    value is that (a camera's auto exposure; None: exposure 1). ``seed`` seeds the sampler
    and the materials: the same inputs give the same image. mitsuba's pinhole camera has
    square pixels: the mean of fx and fy serves for both axes (:func:`check_camera` allows
    at most a pixel of difference at the image's edges).
    """
    mi = _mitsuba()
    if len(meshes) != len(poses):
        raise ValueError(f"{len(meshes)} meshes but {len(poses)} poses")
    W, H = camera.width, camera.height
    focal = check_camera(camera)
    rng = np.random.default_rng([seed, 52711])
    fov_x = math.degrees(2.0 * math.atan(0.5 * W / focal))
    scene: dict = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(settings.max_depth), "hide_emitters": True},
        "sensor": {
            "type": "perspective", "fov_axis": "x", "fov": fov_x, "near_clip": 1.0, "far_clip": 1e5,
            # mitsuba's camera looks along +z with x to the left and y up; posekit's (OpenCV's)
            # x points right and y down: a half turn about z.
            "to_world": mi.ScalarTransform4f.scale([-1.0, -1.0, 1.0]),
            # The offsets are of the image centre from the principal point, in image widths / heights.
            # posekit's rays pass through pixel (u, v) at u, v; mitsuba's through its centre, u + 0.5.
            "principal_point_offset_x": (0.5 * W - camera.cx - 0.5) / W,
            "principal_point_offset_y": (0.5 * H - camera.cy - 0.5) / H,
            "film": {"type": "hdrfilm", "width": W, "height": H, "pixel_format": "rgba",
                     "rfilter": {"type": "gaussian"}},
            "sampler": {"type": "independent", "sample_count": int(settings.spp), "seed": int(seed) % (2**31)},
        },
    }
    if ambient > 0:
        scene["ambient"] = {"type": "constant", "radiance": {"type": "rgb", "value": [float(ambient)] * 3}}
    for k, lt in enumerate(lights):
        d = np.asarray(lt.direction, np.float64)
        scene[f"light{k}"] = {"type": "directional", "direction": (d / np.linalg.norm(d)).tolist(),
                              "irradiance": {"type": "rgb", "value": [math.pi * float(lt.intensity)] * 3}}
    with tempfile.TemporaryDirectory(prefix="posekit-pt-") as tmp:
        for k, (mesh, pose) in enumerate(zip(meshes, poses)):
            v = np.asarray(mesh.vertices, np.float64) @ pose.R.T + pose.t
            n = None if mesh.vertex_normals is None else np.asarray(mesh.vertex_normals, np.float64) @ pose.R.T
            path = Path(tmp) / f"m{k}.ply"
            textured = mesh.texture is not None and mesh.uv is not None
            _write_ply(path, v.astype(np.float32), np.asarray(mesh.faces), None if n is None else n.astype(np.float32),
                       np.asarray(mesh.uv, np.float32) if textured else None,
                       mesh.vertex_colors if (mesh.vertex_colors is not None and not textured) else None)
            # Without vertex normals a mesh is shaded flat, face by face (as posekit's raycaster does).
            scene[f"m{k}"] = {"type": "ply", "filename": str(path), "face_normals": n is None,
                              "bsdf": _material(mi, mesh, rng, settings.gloss)}
        import drjit as dr

        threads = int(settings.threads) or (os.cpu_count() or 1)
        if dr.thread_count() != threads:  # the count is the process's: set it back for "every core" too
            dr.set_thread_count(threads)
        loaded = mi.load_dict(scene)
        img = np.array(mi.render(loaded), dtype=np.float32)  # (H, W, 4) linear RGB, alpha
    alpha = np.clip(img[..., 3], 0.0, 1.0)
    rgb = np.clip(img[..., :3], 0.0, None)
    with np.errstate(invalid="ignore", divide="ignore"):
        rgb = np.where(alpha[..., None] > 1e-6, rgb / np.maximum(alpha[..., None], 1e-6), 0.0)
    back = np.zeros((H, W, 3), np.float32) if background is None else np.asarray(background, np.float32)

    def develop(exposure: float) -> np.ndarray:
        display = np.clip(exposure * rgb, 0.0, 1.0) ** (1.0 / _GAMMA) * 255.0
        return alpha[..., None] * display + (1.0 - alpha[..., None]) * back

    exposure = 1.0
    if mean_brightness is not None:  # a camera's auto exposure: scale the light until the mean matches
        lo, hi = 1.0 / 64, 64.0
        for _ in range(20):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if develop(mid).mean() < mean_brightness else (lo, mid)
        exposure = math.sqrt(lo * hi)
    return np.clip(np.round(develop(exposure)), 0, 255).astype(np.uint8), alpha
