"""Tiny BOP datasets for the metric tests, written with BopWriter from renders."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from posekit.datasets import BopDataset, Target
from posekit.datasets.writer import BopWriter, GtWrite
from posekit.render import Renderer, projected_window
from posekit.types import CameraIntrinsics, Mesh, Pose

CAM = CameraIntrinsics(572.4, 573.6, 325.3, 242.0, 640, 480)


def plane(z: float, half: float = 2000.0) -> Mesh:
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], np.float32)
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]], np.int32))


def build_dataset(
    root: Path,
    meshes: Mapping[int, Mesh],
    images: Sequence[Sequence[tuple[int, Pose]]],
    symmetries: Mapping[int, dict] | None = None,
    camera: CameraIntrinsics = CAM,
    table_mm: float | None = 900.0,
    targets: bool = True,
    scene_id: int = 1,
) -> BopDataset:
    """Write one scene of ``images`` (each a list of (obj_id, pose)) and return the dataset.

    Depth and masks come from the renderer; a fronto-parallel table at
    ``table_mm`` fills the background (None: missing depth there). Targets
    count the instances at least 10 % visible.
    """
    writer = BopWriter(root)
    writer.write_models(dict(meshes), symmetries=symmetries)
    writer.write_camera(camera, 1.0)
    ren = Renderer({**meshes, "table": plane(table_mm or 1.0)})
    all_targets = []
    with writer.scene("test", scene_id) as scene:
        for im_id, objs in enumerate(images):
            items = list(objs) + ([("table", Pose.identity())] if table_mm else [])
            out = ren.render(camera, items, colour=True)
            gts = []
            for i, (obj_id, pose) in enumerate(objs):
                window = projected_window(meshes[obj_id].vertices, pose, camera)
                alone = ren.render(camera, [(obj_id, pose)], colour=False, roi=window).depth > 0 if window \
                    else np.zeros((camera.height, camera.width), bool)
                gts.append(GtWrite(obj_id, pose, alone, out.instance == i))
            scene.add_image(im_id, out.rgb, out.depth, camera, 0.1, gts)
            counts: dict[int, int] = {}
            for g in gts:
                if g.mask.any() and g.mask_visib.sum() >= 0.1 * g.mask.sum():
                    counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
            all_targets += [Target(scene_id, im_id, o, n) for o, n in sorted(counts.items())]
    if targets:
        writer.write_targets(all_targets)
    return BopDataset(root)


def rot(axis, deg: float) -> np.ndarray:
    from posekit.datasets import rotation_about_axis

    return rotation_about_axis(np.radians(deg), axis)[0]


def bench_meshes() -> tuple[dict[int, Mesh], dict[int, dict]]:
    """Five eval-model-like meshes (1.5k to 2.6k vertices) and their BOP symmetries.

    1: subdivided box (discrete 180-degree symmetries), 2: cylinder (continuous
    about z plus a flip: 630 transforms), 3: sphere-like icosphere (no symmetry
    declared), 4: capsule (continuous about z), 5: flat box (no symmetry).
    """
    import trimesh

    from posekit.datasets import symmetry_spec

    def mesh(tm) -> Mesh:
        return Mesh(np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int32))

    def subdivided(tm, times):
        for _ in range(times):
            tm = tm.subdivide()
        return tm

    box = subdivided(trimesh.creation.box((70, 50, 30)), 4)
    cyl = subdivided(trimesh.creation.cylinder(radius=25, height=80, sections=64), 2)
    sph = trimesh.creation.icosphere(subdivisions=4, radius=30)
    cap = trimesh.creation.capsule(height=50, radius=18, count=[48, 48])
    flat = subdivided(trimesh.creation.box((90, 60, 12)), 4)
    flip_z = np.diag([1.0, -1.0, -1.0, 1.0])
    rz = np.diag([-1.0, -1.0, 1.0, 1.0])
    syms = {
        1: symmetry_spec(discrete=np.stack([rz, flip_z, rz @ flip_z])),
        2: symmetry_spec(discrete=np.stack([flip_z]), axes=[(0, 0, 1)]),
        4: symmetry_spec(axes=[(0, 0, 1)]),
    }
    return {1: mesh(box), 2: mesh(cyl), 3: mesh(sph), 4: mesh(cap), 5: mesh(flat)}, syms


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def bench_dataset(root: Path, n_images: int = 100, per_object: int = 2, seed: int = 0) -> BopDataset:
    """``n_images`` 640x480 images, each with ``per_object`` instances of the 5 bench meshes on a grid."""
    rng = np.random.default_rng(seed)
    meshes, syms = bench_meshes()
    cells = [(x, y) for x in (-200, -100, 0, 100, 200) for y in (-110, 0, 110)]
    images = []
    for _ in range(n_images):
        spots = rng.permutation(len(cells))[: 5 * per_object]
        objs = []
        for k, spot in enumerate(spots):
            x, y = cells[spot]
            t = np.array([x + rng.uniform(-10, 10), y + rng.uniform(-10, 10), rng.uniform(650, 800)])
            objs.append((k % 5 + 1, Pose(random_rotation(rng), t)))
        images.append(objs)
    return build_dataset(root, meshes, images, symmetries=syms, table_mm=950.0)


def noisy_pose(pose: Pose, rng: np.random.Generator, rot_deg: float, trans_mm: float) -> Pose:
    """``pose`` rotated by ``rot_deg`` about a random axis (object frame), moved ``trans_mm`` in a random direction."""
    axis = rng.normal(size=3)
    d = rng.normal(size=3)
    R = pose.R @ rot(axis, rot_deg) if rot_deg else pose.R
    return Pose(R, pose.t + trans_mm * d / np.linalg.norm(d))
