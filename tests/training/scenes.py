"""Tiny BOP datasets of coloured boxes for the detector tests (rendered here, no download)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from posekit.datasets.writer import BopWriter, GtWrite
from posekit.render import Light, Renderer
from posekit.types import CameraIntrinsics, Mesh, Pose

#: Per object: size in mm and a base colour.
OBJECTS = {
    1: ((60.0, 40.0, 30.0), (220, 60, 40)),
    2: ((36.0, 36.0, 70.0), (40, 90, 220)),
    3: ((80.0, 24.0, 24.0), (60, 200, 70)),
    4: ((44.0, 44.0, 44.0), (230, 200, 40)),
    5: ((70.0, 50.0, 16.0), (200, 60, 200)),
    6: ((30.0, 60.0, 40.0), (40, 200, 210)),
}


def box_mesh(size: tuple[float, float, float], colour: tuple[int, int, int]) -> Mesh:
    """A box of ``size`` mm, 8 vertices shaded from ``colour`` (darker towards one corner)."""
    sx, sy, sz = (s / 2.0 for s in size)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    shade = 0.6 + 0.4 * (v - v.min(0)) / np.ptp(v, axis=0)
    colours = np.clip(np.array(colour)[None] * shade.mean(1, keepdims=True), 0, 255).astype(np.uint8)
    return Mesh(v, f, vertex_colors=colours)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array([[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                     [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                     [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]])


def _background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A checkerboard table in random colours (unlike the training's procedural backgrounds)."""
    cell = int(rng.integers(8, 24))
    v, u = np.mgrid[0:h, 0:w]
    board = ((u // cell + v // cell) % 2).astype(bool)
    a, b = rng.integers(60, 200, 3), rng.integers(60, 200, 3)
    return np.where(board[..., None], a, b).astype(np.uint8)


def make_dataset(root: Path, *, n_objects: int = 2, width: int = 128, height: int = 96,
                 splits: dict[str, int] | None = None, per_image: int = 2, distance_mm: float = 400.0,
                 seed: int = 0, gray: bool = False) -> Path:
    """Write a BOP dataset of ``n_objects`` boxes, ``per_image`` instances per image.

    Args:
        splits: images per split (one scene each); default 6 train_pbr, 3 val, 3 test.
        distance_mm: distance of the table; objects stand 0-100 mm in front of it.
        gray: write gray/ images (as ITODD) instead of rgb/.
    """
    splits = splits or {"train_pbr": 6, "val": 3, "test": 3}
    rng = np.random.default_rng(seed)
    f = 572.4 * width / 320.0
    camera = CameraIntrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)
    meshes = {o: box_mesh(*OBJECTS[o]) for o in list(OBJECTS)[:n_objects]}
    writer = BopWriter(root)
    writer.write_models(meshes)
    writer.write_camera(camera, 1.0)
    renderer = Renderer(meshes)
    for s_index, (split, count) in enumerate(splits.items()):
        scene = writer.scene(split, 1)
        for im in range(count):
            objs = [int(o) for o in rng.choice(list(meshes), per_image, replace=per_image > len(meshes))]
            poses = []
            for _ in objs:
                z = distance_mm - rng.uniform(0, 100)
                x, y = rng.uniform(-0.35, 0.35) * width * z / f, rng.uniform(-0.3, 0.3) * height * z / f
                poses.append(Pose(_rotation(rng), np.array([x, y, z])))
            bg = _background(rng, width, height)
            out = renderer.render(camera, list(zip(objs, poses)), background=bg,
                                  lights=(Light((0.2, 0.4, 1.0), 0.7),))
            depth = np.where(out.depth > 0, out.depth, distance_mm).astype(np.float32)
            inst = []
            for i, (o, p) in enumerate(zip(objs, poses)):
                full = renderer.render(camera, [(o, p)], colour=False).instance == 0
                inst.append(GtWrite(o, p, full, out.instance == i))
            rgb = out.rgb
            if gray:
                rgb = np.repeat(rgb.mean(axis=2, keepdims=True).astype(np.uint8), 3, axis=2)
            scene.add_image(im, rgb, depth, camera, 1.0, inst)
        scene.close()
        if gray:
            (root / split / "000001" / "rgb").rename(root / split / "000001" / "gray")
    return root
