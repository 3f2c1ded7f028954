"""The generator's output, read back by the BOP reader and checked by independent routes."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from posekit.datasets import BopDataset, Target
from posekit.errors import PosekitError
from posekit.render import Renderer
from posekit.synth import SplitSize, generate, generate_from_models
from posekit.synth.generator import MIN_VISIB_FRACT, _prepare_out
from posekit.synth.objects import catalogue
from posekit.types import bbox_from_mask

from ._helpers import TINY_SEED, TINY_SIZE


def test_every_profile_reads_back(tiny_datasets, profile_name):
    ds = BopDataset(tiny_datasets(profile_name))
    specs = catalogue(profile_name)
    assert ds.name == profile_name and ds.obj_ids == [s.obj_id for s in specs]
    assert ds.splits == ["test", "train_pbr"]
    assert ds.default_camera.width == TINY_SIZE[0] and ds.default_camera.height == TINY_SIZE[1]
    models, evals = ds.models(), ds.models_eval()
    for spec in specs:
        assert len(models[spec.obj_id].mesh.faces) == len(spec.mesh.faces)
        assert len(evals[spec.obj_id].mesh.vertices) <= 2000
        extent = np.ptp(spec.mesh.vertices.astype(np.float64), axis=0)  # the box's side <= diameter <= diagonal
        assert extent.max() - 1e-3 <= models[spec.obj_id].diameter <= np.linalg.norm(extent) + 1e-3
    split = ds.split("test")
    assert len(split.image_keys()) == 2
    n_instances = 0
    expected_targets = []
    for sid, im in split.image_keys():
        frame = split.frame(sid, im)
        assert frame.rgb.shape == (TINY_SIZE[1], TINY_SIZE[0], 3)
        units = frame.depth / 0.1
        assert np.allclose(units, np.round(units), atol=1e-3)  # quantised to depth_scale
        assert (frame.depth > 0).mean() > 0.3
        counts = {}
        for gt in split.gt(sid, im):
            vis, full = split.mask(sid, im, gt.gt_index), split.mask(sid, im, gt.gt_index, visible=False)
            assert full.any() and not (vis & ~full).any()  # visible part of the full silhouette
            assert gt.visib_fract == pytest.approx(vis.sum() / full.sum(), abs=1e-5)
            if vis.any():
                assert gt.bbox_visib == bbox_from_mask(vis)
            if gt.visib_fract >= MIN_VISIB_FRACT:
                counts[gt.obj_id] = counts.get(gt.obj_id, 0) + 1
            n_instances += 1
        expected_targets += [Target(sid, im, o, n) for o, n in sorted(counts.items())]
    assert n_instances >= 2
    assert split.targets() == expected_targets


def test_symmetry_files(tiny_datasets):
    ycbv = BopDataset(tiny_datasets("ycbv-like"))
    info = ycbv.models_info
    geo = json.loads((ycbv.root / "models" / "models_symmetries_geometric.json").read_text())
    can, brick = ycbv.models()[1], ycbv.models()[6]
    # The can's label breaks its shape's symmetry: nothing for BOP, the axis for the featurepoint verifier.
    assert "symmetries_continuous" not in info[1] and "symmetries_discrete" not in info[1]
    assert geo["1"]["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
    assert len(can.symmetries) == 1 and len(can.geometric_symmetries) > 100
    # A plain-coloured box keeps its three 180-degree turns in both files.
    assert len(brick.symmetries) == 4 and len(brick.geometric_symmetries) == 4
    tless = BopDataset(tiny_datasets("tless-like"))
    geo = json.loads((tless.root / "models" / "models_symmetries_geometric.json").read_text())
    for obj_id, entry in tless.models_info.items():
        sym = {k: v for k, v in entry.items() if k.startswith("symmetries")}
        assert sym == geo[str(obj_id)] and sym  # texture-less: the shape's symmetries are the ones
    assert len(tless.models()[3].symmetries) == 12  # hexagonal prism: 6 turns x 2 flips


def test_deterministic_bit_for_bit(tiny_datasets, tmp_path):
    first = tiny_datasets("tless-like")
    again = generate("tless-like", tmp_path / "tless-like", TINY_SEED, sizes={"train_pbr": SplitSize(1, 1),
                     "test": SplitSize(1, 2)}, width=TINY_SIZE[0], height=TINY_SIZE[1], progress=False).root
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert len(files) > 20
    for rel in files:
        assert (first / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = generate("tless-like", tmp_path / "other", TINY_SEED + 1, sizes={"test": SplitSize(1, 1)},
                     width=TINY_SIZE[0], height=TINY_SIZE[1], progress=False).root
    rgb = "test/000001/rgb/000000.png"
    assert (other / rgb).read_bytes() != (first / rgb).read_bytes()


def test_masks_and_depth_agree_with_the_renderer(tiny_datasets):
    ds = BopDataset(tiny_datasets("ycbv-like"))
    split = ds.split("test")
    meshes = {k: m.mesh for k, m in ds.models().items()}
    checked = 0
    for sid, im in split.image_keys():
        frame = split.frame(sid, im)
        gts = split.gt(sid, im)
        alone = Renderer(meshes)
        together = alone.render(frame.camera, [(g.obj_id, g.pose) for g in gts], colour=False)
        for k, gt in enumerate(gts):
            silhouette = alone.render(frame.camera, [(gt.obj_id, gt.pose)], colour=False).depth > 0
            full = split.mask(sid, im, gt.gt_index, visible=False)
            vis = split.mask(sid, im, gt.gt_index)
            assert (silhouette ^ full).sum() <= 2 + 0.01 * full.sum()  # GT poses are rounded in JSON
            front = together.instance == k  # distractors can only hide more
            assert (vis & ~front).sum() <= 2 + 0.01 * vis.sum()
            measured = frame.depth[vis & front & (frame.depth > 0)]
            rendered = together.depth[vis & front & (frame.depth > 0)]
            if len(measured) > 20:
                assert np.median(np.abs(measured - rendered)) < 4.0  # mm: sensor noise at ~1 m
                checked += 1
    assert checked >= 2


def test_refuses_to_overwrite(tmp_path):
    (tmp_path / "ds" / "test").mkdir(parents=True)
    with pytest.raises(PosekitError, match=r"test already exist.*--force"):
        generate("tless-like", tmp_path / "ds", sizes={"test": SplitSize(1, 1)}, progress=False)
    (tmp_path / "ds" / "test" / "old.txt").write_text("x")
    _prepare_out(tmp_path / "ds", ["test"], force=True)
    assert not (tmp_path / "ds" / "test").exists()


def test_models_mode_renders_train_and_val(tiny_datasets, tmp_path):
    src = tiny_datasets("icbin-like")
    out = tmp_path / "icbin-train"
    sizes = {"train_pbr": SplitSize(1, 2), "val": SplitSize(1, 1)}
    report = generate_from_models(src / "models", out, 3, sizes=sizes, progress=False)
    assert report.images == {"train_pbr": 2, "val": 1}
    ds = BopDataset(out)
    assert ds.splits == ["train_pbr", "val"] and ds.obj_ids == [1, 2]
    assert (out / "models" / "models_symmetries_geometric.json").is_file() and (out / "models_eval").is_dir()
    assert ds.default_camera == BopDataset(src).default_camera  # camera.json copied: same image size
    assert all(g.obj_id in (1, 2) for k in ds.split("val").image_keys() for g in ds.split("val").gt(*k))
    assert cv2.imread(str(next((out / "train_pbr" / "000001" / "rgb").glob("*.jpg")))).shape == (120, 160, 3)
    with pytest.raises(PosekitError, match="already exist"):
        generate_from_models(src, out, sizes=sizes, progress=False)
    with pytest.raises(PosekitError, match="train_pbr and val only"):
        generate_from_models(src, tmp_path / "x", sizes={"test": SplitSize(1, 1)}, progress=False)


@pytest.mark.slow  # two spawned workers import open3d and pybullet: several seconds
def test_worker_processes_write_the_same_files(tmp_path):
    sizes = {"train_pbr": SplitSize(1, 1), "test": SplitSize(2, 1)}
    kw = dict(sizes=sizes, width=96, height=72, progress=False)
    one = generate("ycbv-like", tmp_path / "one" / "ycbv-like", 5, workers=1, **kw).root
    two = generate("ycbv-like", tmp_path / "two" / "ycbv-like", 5, workers=2, **kw).root
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file())
    assert all((one / f).read_bytes() == (two / f).read_bytes() for f in files)
    assert len(json.loads((two / "test_targets_bop19.json").read_text())) >= 1


def test_models_renders_are_relit_with_the_same_geometry(tiny_datasets, tmp_path):
    """Relighting changes the objects' colours only: the same GT, masks and depth as the plain render."""
    src = tiny_datasets("icbin-like")
    sizes = {"train_pbr": SplitSize(1, 1)}
    lit = BopDataset(generate_from_models(src / "models", tmp_path / "lit", 3, sizes=sizes, progress=False).root)
    flat = BopDataset(generate_from_models(src / "models", tmp_path / "flat", 3, sizes=sizes, progress=False,
                                           relight=False).root)
    a, b = lit.split("train_pbr"), flat.split("train_pbr")
    key = a.image_keys()[0]
    fa, fb = a.frame(*key), b.frame(*key)
    np.testing.assert_array_equal(fa.depth, fb.depth)
    assert [g.obj_id for g in a.gt(*key)] == [g.obj_id for g in b.gt(*key)]
    objects = np.zeros(fa.depth.shape, bool)
    for g in a.gt(*key):
        np.testing.assert_array_equal(a.mask(*key, g.gt_index), b.mask(*key, g.gt_index))
        objects |= a.mask(*key, g.gt_index)
    diff = np.abs(fa.rgb.astype(int) - fb.rgb).sum(-1)  # summed over RGB, 0-765
    assert objects.any() and diff[objects].mean() > 15


def test_models_mode_takes_a_tless_root_by_its_cad_models(tiny_datasets, tmp_path):
    """`posekit synth --models ~/bop/tless`: T-LESS's root has models_cad/ (and models_reconst/), no models/."""
    import shutil

    root = tmp_path / "tless"
    shutil.copytree(tiny_datasets("icbin-like"), root)
    shutil.copytree(root / "models", root / "models_reconst")
    (root / "models").rename(root / "models_cad")
    out = tmp_path / "tless-train"
    generate_from_models(root, out, 3, sizes={"train_pbr": SplitSize(1, 1)}, progress=False)
    assert BopDataset(out).obj_ids == [1, 2] and (out / "models" / "obj_000001.ply").is_file()


def test_models_mode_takes_the_distractors_and_the_camera_distance(tiny_datasets, tmp_path):
    from posekit.synth.generator import models_profile
    from posekit.synth.scene import build_scene

    assert models_profile("x", [100.0]).distractors == (3, 6)  # as before the option
    profile = models_profile("x", [100.0], (12, 14))
    meshes = {1: BopDataset(tiny_datasets("icbin-like")).models()[1].mesh}
    for seed in range(3):
        scene = build_scene(profile, meshes, np.random.default_rng(seed), (64, 48))
        kept = sum(o.key.startswith("distractor") for o in scene.objects)
        assert 10 <= kept <= 14  # drawn from 12-14; one may roll off the table
    assert models_profile("x", [100.0]).distance_mm == (450.0, 800.0)  # 3.5-6.5 diameters, at least 450-800
    assert models_profile("x", [300.0]).distance_mm == (1050.0, 1950.0)
    assert models_profile("x", [100.0], distance_mm=(660, 1280)).distance_mm == (660.0, 1280.0)
    src = tiny_datasets("icbin-like")
    with pytest.raises(PosekitError, match="distance 900-700 mm"):
        generate_from_models(src / "models", tmp_path / "x", sizes={"train_pbr": SplitSize(1, 1)}, progress=False,
                             distance_mm=(900, 700))
    with pytest.raises(PosekitError, match="distractors 5-2"):
        generate_from_models(src / "models", tmp_path / "x", sizes={"train_pbr": SplitSize(1, 1)}, progress=False,
                             distractors=(5, 2))
