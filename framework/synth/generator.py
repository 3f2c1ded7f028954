"""Synthetic BOP datasets: models, then train_pbr / val / test scenes with ground truth.

:func:`generate` makes a dataset of one of the :data:`~posekit.synth.profiles.PROFILES`;
:func:`generate_from_models` renders training and validation scenes of the
models of any BOP dataset (how a detector is trained for a real dataset
without real training images). Both are deterministic for a seed: every
random choice draws from a Generator seeded by (seed, split, scene[, image]).
"""
from __future__ import annotations

import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets.bop import Target
from ..datasets.writer import BopWriter, GtWrite, dump_json
from ..errors import PosekitError
from ..types import CameraIntrinsics, Mesh, Pose
from .pathtrace import PathTraceSettings
from .profiles import FULL_SIZES, QUICK_SIZES, Profile, SplitSize, get_profile
from .sensor import DepthSensor, color_noise

__all__ = ["generate", "generate_from_models", "default_camera", "SynthReport", "SPLITS", "MIN_VISIB_FRACT"]

#: Split name -> code mixed into the seeds, and the image format BOP uses for it.
SPLITS: dict[str, tuple[int, str]] = {"train_pbr": (0, ".jpg"), "val": (1, ".png"), "test": (2, ".png")}
#: BOP 19: targets are instances at least this visible.
MIN_VISIB_FRACT = 0.1
DEPTH_SCALE = 0.1  # mm per depth unit


@dataclass
class SynthReport:
    """What a generation wrote: images per split, seconds, and the root folder."""

    root: Path
    images: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def total_images(self) -> int:
        return sum(self.images.values())


def default_camera(width: int = 640, height: int = 480) -> CameraIntrinsics:
    """BOP-like (LM / PrimeSense) intrinsics scaled to ``width`` x ``height``."""
    sx, sy = width / 640.0, height / 480.0
    return CameraIntrinsics(572.4 * sx, 573.6 * sy, 325.3 * sx, 242.0 * sy, width, height)


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *keys]))


def _prepare_out(out: Path, splits: Sequence[str], force: bool, also: Sequence[str] = ()) -> None:
    """Refuse to overwrite ``splits`` and ``also`` folders (unless ``force``, which removes them)."""
    existing = [s for s in [*splits, *also] if (out / s).exists()]
    if existing and not force:
        raise PosekitError(
            f"{out}: {', '.join(existing)} already exist{'s' if len(existing) == 1 else ''}; use another --out "
            "or pass --force to replace them"
        )
    if force:
        for name in [*splits, *also]:
            if (out / name).is_dir():
                shutil.rmtree(out / name)
        if "test" in splits:
            (out / "test_targets_bop19.json").unlink(missing_ok=True)  # would describe the old test split
    out.mkdir(parents=True, exist_ok=True)


# --------------------------------------------------------------------------- one image
@dataclass
class _Frame:
    rgb: np.ndarray
    depth: np.ndarray
    instances: list[GtWrite]


def _relight(out, scene, poses: Sequence[Pose], renderer, camera: CameraIntrinsics, rng: np.random.Generator):
    """``out`` with its objects' pixels lit by :func:`~posekit.synth.lighting.shade` (shadows among them too)."""
    from ..render import RenderOutput, pixel_rays
    from .lighting import shade

    hit = out.instance >= 0
    if not hit.any():
        return out
    albedo = renderer.render(camera, [(o.key, p) for o, p in zip(scene.objects, poses)], colour=True, lights=(),
                             ambient=1.0).rgb
    verts, faces, base = [], [], 0
    for o, p in zip(scene.objects, poses):
        verts.append(np.asarray(o.mesh.vertices, np.float64) @ p.R.T + p.t)
        faces.append(np.asarray(o.mesh.faces) + base)
        base += len(o.mesh.vertices)
    points = pixel_rays(camera)[..., 3:][hit] * out.depth[hit][:, None]
    reach = 0.25 * float(np.median([np.ptp(np.asarray(o.mesh.vertices), axis=0).max() for o in scene.objects]))
    rgb = np.array(out.rgb)
    rgb[hit] = shade(albedo[hit].astype(np.float32) / 255.0, points.astype(np.float32), out.normals[hit],
                     (np.concatenate(verts), np.concatenate(faces)), rng, reach)
    return RenderOutput(out.depth, out.instance, out.normals, rgb)


def _render_image(renderer, silhouettes, scene, profile: Profile, camera: CameraIntrinsics, sensor: DepthSensor,
                  rng: np.random.Generator, relight: bool = False, pathtraced: PathTraceSettings | None = None
                  ) -> _Frame:
    """Render, add sensor noise, and cut the masks of one camera view of ``scene``.

    ``relight``: random coloured lights with highlights, shadows and ambient occlusion on
    the objects (:func:`~posekit.synth.lighting.shade`) instead of the scene's Lambertian lights.
    ``pathtraced``: the colour image path-traced instead (:mod:`posekit.synth.pathtrace`), from the
    same meshes, poses, table and lights; depth, masks and poses stay the raycast's, and so does
    every draw of ``rng`` (the path tracer seeds from a child of it).
    """
    from .scene import camera_pose, composite_table, lights_in_camera

    cam_from_world = camera_pose(scene, profile, rng)
    poses = [cam_from_world @ Pose.from_matrix(o.world) for o in scene.objects]
    lights = lights_in_camera(scene, cam_from_world)
    out = renderer.render(camera, [(o.key, p) for o, p in zip(scene.objects, poses)], colour=True,
                          lights=lights, ambient=scene.ambient, background=scene.background)
    if relight:  # its own stream, so that the poses and the sensor noise stay those of the plain render
        out = _relight(out, scene, poses, renderer, camera, rng.spawn(1)[0])
    out = composite_table(out, scene.table, cam_from_world, camera, lights, scene.ambient, len(scene.objects))
    if pathtraced is not None:
        from ..render import RenderOutput
        from .pathtrace import pathtrace
        from .scene import table_mesh

        seed = int(rng.spawn(1)[0].integers(0, 2**31 - 1))
        rgb, _ = pathtrace([o.mesh for o in scene.objects] + [table_mesh(scene.table)], poses + [cam_from_world],
                           camera, lights, scene.ambient, scene.background, settings=pathtraced, seed=seed,
                           mean_brightness=float(out.rgb.mean()))  # exposed as bright as the raycast image
        out = RenderOutput(out.depth, out.instance, out.normals, rgb)
    targets = scene.targets
    full = silhouettes([o.mesh for o in targets], poses[: len(targets)], camera)
    instances = []
    for i, obj in enumerate(targets):
        visible = out.instance == i
        silhouette = full[i] | visible  # a ray grazing an edge may hit in one cast and miss in the other
        if silhouette.any():  # instances outside the image are not annotated
            instances.append(GtWrite(obj.obj_id, poses[i], silhouette, visible))
    depth = sensor.measure(out.depth, out.normals, camera, rng)
    return _Frame(color_noise(out.rgb, rng), depth, instances)


# --------------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class _Job:
    """Everything a scene needs (pickled once into each worker process)."""

    root: Path
    profile: Profile
    meshes: Mapping[int, Mesh]
    camera: CameraIntrinsics
    seed: int
    sizes: Mapping[str, SplitSize]
    relight: bool = False
    pathtraced: PathTraceSettings | None = None


def _write_scene(job: _Job, split: str, scene_id: int, tick) -> list[Target]:
    """Build, render and write one scene folder; ``tick(1)`` after each image; return its BOP 19 targets."""
    from ..render import Renderer
    from .scene import Silhouettes, build_scene

    code, ext = SPLITS[split]
    camera = job.camera
    sensor = DepthSensor(depth_scale=DEPTH_SCALE)
    scene = build_scene(job.profile, job.meshes, _rng(job.seed, code, scene_id), (camera.width, camera.height))
    renderer = Renderer({o.key: o.mesh for o in scene.objects})
    silhouettes = Silhouettes()
    targets: list[Target] = []
    with BopWriter(job.root, ext).scene(split, scene_id) as sw:
        for im_id in range(job.sizes[split].images):
            frame = _render_image(renderer, silhouettes, scene, job.profile, camera, sensor,
                                  _rng(job.seed, code, scene_id, im_id + 1), job.relight, job.pathtraced)
            sw.add_image(im_id, frame.rgb, frame.depth, camera, DEPTH_SCALE, frame.instances)
            targets += _targets(scene_id, im_id, frame.instances)
            tick(1)
    return targets


_WORKER: dict[str, Any] = {}


def _init_worker(job: _Job, queue) -> None:
    _WORKER.update(job=job, queue=queue)


def _worker_scene(split: str, scene_id: int) -> list[Target]:
    return _write_scene(_WORKER["job"], split, scene_id, _WORKER["queue"].put)


def auto_workers(scenes: int) -> int:
    """Worker processes for ``scenes`` scenes: one per 4 scenes (a worker's start-up costs about a scene),
    at most one per CPU core and at most 4."""
    import os

    return max(1, min(4, os.cpu_count() or 1, scenes // 4))


def _run_scenes(job: _Job, tasks: Sequence[tuple[str, int]], workers: int, bar) -> dict[tuple[str, int], list[Target]]:
    """Every (split, scene_id) task, in this process or in ``workers`` spawned processes (0: :func:`auto_workers`).

    Each scene draws only from its own seeds, so the files are the same
    whatever the number of workers.
    """
    if workers <= 0:
        workers = auto_workers(len(tasks))
    if workers <= 1 or len(tasks) <= 1:
        return {task: _write_scene(job, *task, bar.update) for task in tasks}
    if job.pathtraced is not None and job.pathtraced.threads == 0:  # the workers share the cores
        job = replace(job, pathtraced=replace(job.pathtraced, threads=1))
    import multiprocessing
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("spawn")  # never fork a process that has run open3d's thread pool
    ticks = ctx.Queue()

    def drain() -> None:
        while True:
            try:
                bar.update(ticks.get_nowait())
            except queue_mod.Empty:
                return

    results = {}
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=ctx, initializer=_init_worker,
                             initargs=(job, ticks)) as pool:
        futures = {pool.submit(_worker_scene, *task): task for task in tasks}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.25)
            drain()
            for fut in done:
                results[futures[fut]] = fut.result()
    drain()
    return results


def _targets(scene_id: int, im_id: int, instances: Sequence[GtWrite]) -> list[Target]:
    """Per object, the instances visible at least :data:`MIN_VISIB_FRACT` (BOP 19)."""
    counts: dict[int, int] = {}
    for inst in instances:
        n_all = int(np.count_nonzero(inst.mask))
        if n_all and np.count_nonzero(inst.mask_visib) / n_all >= MIN_VISIB_FRACT:
            counts[inst.obj_id] = counts.get(inst.obj_id, 0) + 1
    return [Target(scene_id, im_id, obj, n) for obj, n in sorted(counts.items())]


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="img", disable=not enabled, dynamic_ncols=True)


def _eval_mesh(mesh: Mesh, max_vertices: int = 2000) -> Mesh:
    """The mesh for models_eval/: itself, or decimated to about ``max_vertices``."""
    from .meshes import decimate, make_mesh, merge_vertices

    if len(mesh.vertices) <= max_vertices:
        return mesh
    v, f = merge_vertices(mesh.vertices, mesh.faces)  # seams and sharp edges: same shape, fewer vertices
    if len(v) > max_vertices:
        v, f = decimate(v, f, 2 * max_vertices - 4)
    return make_mesh(v, f)


def _render_splits(job: _Job, workers: int, progress: bool, report: SynthReport) -> None:
    tasks = [(split, sid) for split, size in job.sizes.items() for sid in range(1, size.scenes + 1)]
    total = sum(s.scenes * s.images for s in job.sizes.values())
    with _progress(total, f"synth {job.root.name}", progress) as bar:
        results = _run_scenes(job, tasks, workers, bar)
        bar.update(total - bar.n)  # ticks still in flight from finished workers
    for split, size in job.sizes.items():
        report.images[split] = size.scenes * size.images
    if "test" in job.sizes:
        BopWriter(job.root).write_targets([t for task in tasks if task[0] == "test" for t in results[task]])


def _resolve_sizes(quick: bool, sizes: Mapping[str, SplitSize] | None, splits: Sequence[str]) -> dict[str, SplitSize]:
    base = QUICK_SIZES if quick else FULL_SIZES
    chosen = dict(sizes) if sizes is not None else {k: base[k] for k in splits}
    unknown = set(chosen) - set(SPLITS)
    if unknown:
        raise PosekitError(f"unknown split(s) {', '.join(sorted(unknown))}; splits are {', '.join(SPLITS)}")
    return {k: chosen[k] for k in SPLITS if k in chosen and chosen[k].scenes > 0}


def generate(
    profile: str | Profile,
    out: str | Path,
    seed: int = 0,
    *,
    quick: bool = False,
    sizes: Mapping[str, SplitSize] | None = None,
    width: int = 640,
    height: int = 480,
    force: bool = False,
    progress: bool = True,
    workers: int = 1,
    pathtraced: PathTraceSettings | None = None,
) -> SynthReport:
    """Write a synthetic BOP dataset of ``profile`` under ``out``.

    Args:
        profile: a profile name (``lmo-like``, ``tless-like``, ``icbin-like``, ``ycbv-like``) or a
            Profile named after one of them (its objects, your scene parameters).
        out: the dataset root; its folder name is the dataset's name.
        seed: the same seed gives the same files, bit for bit.
        quick: :data:`QUICK_SIZES` instead of :data:`FULL_SIZES`.
        sizes: scenes x images per split, overriding ``quick`` (splits left out are not written).
        width, height: image size in pixels (intrinsics scale with it).
        force: replace existing split folders instead of refusing.
        progress: show a progress bar.
        workers: processes rendering scenes in parallel, 0 to choose by the amount of work (the
            files do not depend on it).
        pathtraced: path-trace the colour images with these settings (mitsuba 3); the depth, masks,
            poses and test targets are those of the same seed without it.
    """
    from .objects import CATALOGUES, catalogue

    start = time.perf_counter()
    profile = get_profile(profile) if isinstance(profile, str) else profile
    if profile.name not in CATALOGUES:
        raise PosekitError(f"profile {profile.name!r} has no objects; name it after one of {', '.join(CATALOGUES)} "
                           "or use generate_from_models for your own models")
    out = Path(out)
    sizes = _resolve_sizes(quick, sizes, list(SPLITS))
    _prepare_out(out, list(SPLITS), force, also=("models", "models_eval"))
    specs = catalogue(profile.name)
    meshes = {s.obj_id: s.mesh for s in specs}
    writer = BopWriter(out)
    writer.write_models(meshes, {s.obj_id: s.symmetries for s in specs}, {s.obj_id: s.geometric for s in specs},
                        eval_meshes={k: _eval_mesh(m) for k, m in meshes.items()})
    camera = default_camera(width, height)
    writer.write_camera(camera, DEPTH_SCALE)
    _check_pathtrace(pathtraced, camera)
    report = SynthReport(out)
    _render_splits(_Job(out, profile, meshes, camera, seed, sizes, pathtraced=pathtraced), workers, progress, report)
    _write_info(out, profile.name, seed, sizes, {s.obj_id: s.name for s in specs}, pathtraced)
    report.seconds = time.perf_counter() - start
    return report


def _write_info(out: Path, source: str, seed: int, sizes: Mapping[str, SplitSize], names: Mapping[int, str],
                pathtraced: PathTraceSettings | None = None) -> None:
    from .. import __version__

    info = {
        "generator": f"posekit {__version__}",
        "source": source,
        "seed": int(seed),
        "splits": {k: {"scenes": v.scenes, "images_per_scene": v.images} for k, v in sizes.items()},
        "objects": {str(k): v for k, v in sorted(names.items())},
    }
    if pathtraced is not None:
        info["colour"] = {"renderer": "pathtrace (mitsuba 3, scalar_rgb)", "spp": pathtraced.spp,
                          "max_depth": pathtraced.max_depth, "gloss": pathtraced.gloss}
    dump_json(out / "posekit_synth.json", info)


def _check_pathtrace(pathtraced: PathTraceSettings | None, camera: CameraIntrinsics) -> None:
    """Fail before any scene is rendered when path tracing is asked for and cannot run."""
    if pathtraced is not None:
        from .pathtrace import check_ready

        check_ready(camera)


# --------------------------------------------------------------------------- --models
def _models_root(path: Path) -> tuple[Path, Path]:
    """(dataset root, models folder) of a BOP models/ folder or a dataset root holding one."""
    from ..datasets.bop import models_folder_of
    from ..errors import DatasetError

    try:
        folder = models_folder_of(path)  # itself, or the root's models/ (T-LESS's models_cad/)
    except DatasetError:
        folder = path / "models"
    if (folder / "models_info.json").is_file():
        return folder.parent, folder
    raise PosekitError(f"{path}: no models_info.json here nor in {folder}; pass a BOP models/ folder "
                       "or the dataset folder that contains it")


def _load_models(models_dir: Path) -> dict[int, tuple[Mesh, float]]:
    from ..datasets.bop import check_mesh, consistently_wound, load_json
    from ..datasets.ply import read_mesh
    from ..errors import DatasetError

    info = load_json(models_dir / "models_info.json")
    out = {}
    for key, entry in info.items():
        try:
            obj_id, diameter = int(key), float(entry["diameter"])
        except (KeyError, TypeError, ValueError):
            raise DatasetError(f"{models_dir / 'models_info.json'}: object {key!r} needs an integer id and a diameter")
        mesh_path = models_dir / f"obj_{obj_id:06d}.ply"
        mesh = consistently_wound(read_mesh(mesh_path), mesh_path, obj_id)
        check_mesh(models_dir / "models_info.json", obj_id, mesh_path, mesh, diameter)
        out[obj_id] = (mesh, diameter)
    if not out:
        raise DatasetError(f"{models_dir / 'models_info.json'}: no objects")
    return dict(sorted(out.items()))


#: (min, max) distractors per scene of ``synth --models`` unless asked otherwise.
MODELS_DISTRACTORS = (3, 6)


def models_profile(name: str, diameters: Sequence[float], distractors: tuple[int, int] | None = None,
                   distance_mm: tuple[float, float] | None = None) -> Profile:
    """A clutter profile for arbitrary models, with camera distances scaled to their size
    (or ``distance_mm``, the (min, max) camera distance to the scene's centre) and
    ``distractors`` (default :data:`MODELS_DISTRACTORS`)."""
    d = float(np.median(diameters))
    distance = (max(450.0, 3.5 * d), max(800.0, 6.5 * d)) if distance_mm is None else tuple(map(float, distance_mm))
    return Profile(name, f"renders of the models of {name}", targets=(3, 8),
                   distractors=tuple(distractors or MODELS_DISTRACTORS),
                   drop_radius_mm=max(150.0, 1.3 * d), distance_mm=distance)


def generate_from_models(
    models: str | Path,
    out: str | Path,
    seed: int = 0,
    *,
    quick: bool = False,
    sizes: Mapping[str, SplitSize] | None = None,
    force: bool = False,
    progress: bool = True,
    workers: int = 1,
    relight: bool = True,
    pathtraced: PathTraceSettings | None = None,
    distractors: tuple[int, int] | None = None,
    distance_mm: tuple[float, float] | None = None,
) -> SynthReport:
    """Render ``train_pbr`` and ``val`` scenes of the models of a BOP dataset into ``out``.

    ``distractors`` is the (min, max) number of non-target things (YCB scans and primitives)
    dropped around the targets of each scene (default :data:`MODELS_DISTRACTORS`); more make
    a cluttered desk of it.
    ``distance_mm`` is the (min, max) camera distance to the scene's centre (default: 3.5 to
    6.5 median model diameters, at least 450 to 800 mm); give the test images' range, so
    that the renders see the objects at the sizes the test photographs do.

    ``relight`` (default) lights the objects with random coloured lights, highlights,
    shadows and ambient occlusion (:mod:`posekit.synth.lighting`); False shades them as
    the profiles' scenes are (Lambertian). ``pathtraced`` path-traces the colour images instead
    (mitsuba 3; see :func:`generate`), the offline counterpart of BOP's BlenderProc train_pbr.

    ``models`` is a BOP models/ folder or a dataset root holding one. When
    ``out`` is another folder, models/ (and models_eval/, camera*.json) are
    copied there so that ``out`` is a dataset of its own. The root camera.json
    gives the image size and intrinsics when present.
    """
    start = time.perf_counter()
    if distractors is not None and not 0 <= distractors[0] <= distractors[1]:
        raise PosekitError(f"distractors {distractors[0]}-{distractors[1]}: give MIN-MAX with 0 <= MIN <= MAX")
    if distance_mm is not None and not 0 < distance_mm[0] <= distance_mm[1]:
        raise PosekitError(f"distance {distance_mm[0]}-{distance_mm[1]} mm: give MIN-MAX with 0 < MIN <= MAX")
    root, models_dir = _models_root(Path(models))
    out = Path(out)
    sizes = _resolve_sizes(quick, sizes, ["train_pbr", "val"])
    if "test" in sizes:
        raise PosekitError("--models renders train_pbr and val only (a real dataset brings its own test split)")
    same = out.resolve() == root.resolve()
    _prepare_out(out, list(sizes), force, also=() if same else ("models", "models_eval"))
    loaded = _load_models(models_dir)
    camera = _dataset_camera(root)
    if not same:
        shutil.copytree(models_dir, out / "models", dirs_exist_ok=True)
        if (root / "models_eval").is_dir():
            shutil.copytree(root / "models_eval", out / "models_eval", dirs_exist_ok=True)
        cams = sorted(root.glob("camera*.json"))
        for cam in cams:
            shutil.copy2(cam, out / cam.name)
        if not cams:
            BopWriter(out).write_camera(camera, DEPTH_SCALE)
    profile = models_profile(root.name, [d for _, d in loaded.values()], distractors, distance_mm)
    _check_pathtrace(pathtraced, camera)
    report = SynthReport(out)
    # The offline counterpart of BOP's physically based train_pbr: several coloured lights,
    # highlights, shadows and ambient occlusion on the objects (synth.lighting).
    _render_splits(_Job(out, profile, {k: m for k, (m, _) in loaded.items()}, camera, seed, sizes, relight=relight,
                        pathtraced=pathtraced), workers, progress, report)
    _write_info(out, f"models of {models_dir}", seed, sizes, {k: f"obj_{k:06d}" for k in loaded}, pathtraced)
    report.seconds = time.perf_counter() - start
    return report


def _dataset_camera(root: Path) -> CameraIntrinsics:
    from ..datasets.bop import load_json

    cams = sorted(root.glob("camera*.json"))
    if not cams:
        return default_camera()
    raw: dict[str, Any] = load_json(cams[0])
    try:
        return CameraIntrinsics(raw["fx"], raw["fy"], raw["cx"], raw["cy"], raw["width"], raw["height"])
    except (KeyError, ValueError) as exc:
        raise PosekitError(f"{cams[0]}: needs fx, fy, cx, cy, width, height ({exc})") from None

