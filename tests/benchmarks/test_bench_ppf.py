"""How fast PPF voting is: model build, masked per instance, full scene per image, scaling.

Run with ``make bench``. Both estimators run on the same frames of a synthetic
lmo-like test split in one process; the ratio is printed, as is a table of the
voting time against the number of scene points.
"""
import os
import time

import numpy as np
import pytest
import torch

from posekit.datasets import BopDataset
from posekit.plugins.pose.ppf.estimator import PPFFull, PPFMasked
from posekit.plugins.pose.ppf.model import PPFModel, PPFParams
from posekit.types import Detection

N_IMAGES = 3


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from posekit.synth import SplitSize, generate

    root = tmp_path_factory.mktemp("bench-ppf") / "lmo-like"
    generate("lmo-like", root, seed=1, sizes={"test": SplitSize(1, N_IMAGES)}, progress=False)
    return BopDataset(root)


@pytest.fixture(scope="module")
def frames(dataset):
    split = dataset.split("test")
    out = []
    for key in split.target_keys()[:N_IMAGES]:
        frame = split.frame(*key)
        dets = [Detection.from_mask(g.obj_id, 1.0, split.mask(*key, g.gt_index))
                for g in split.gt(*key) if g.visib_fract >= 0.1]
        out.append((frame, [d for d in dets if d.mask.any()]))
    return out


def test_model_build_per_object(benchmark, dataset, tmp_path):
    models = list(dataset.models().values())

    def build_all():
        for m in models:
            PPFModel.build(m, PPFParams(skip_planar_deg=12.0), use_cache=False)

    benchmark.pedantic(build_all, rounds=1, iterations=1)
    per_object = benchmark.stats.stats.mean / len(models)
    benchmark.extra_info["seconds_per_object"] = per_object
    print(f"\nPPF model build: {per_object:.2f} s per object ({len(models)} objects)")


def test_masked_vs_full_same_frames(benchmark, dataset, frames):
    models = dataset.models()
    masked, full = PPFMasked(), PPFFull()
    for m in models.values():  # tables built (or loaded) before timing
        masked.model_for(m)
        full.model_for(m)
    n_inst = sum(len(d) for _, d in frames)

    def run_masked():
        for frame, dets in frames:
            masked.estimate(frame, dets, models)

    benchmark.pedantic(run_masked, rounds=2, iterations=1)
    t_masked = benchmark.stats.stats.mean
    t0 = time.perf_counter()
    for frame, dets in frames:
        full.estimate(frame, None, {d.obj_id: models[d.obj_id] for d in dets})
    t_full = time.perf_counter() - t0
    per_img_masked, per_img_full = t_masked / len(frames), t_full / len(frames)
    benchmark.extra_info.update(masked_s_per_instance=t_masked / n_inst, masked_s_per_image=per_img_masked,
                                full_s_per_image=per_img_full, ratio=per_img_full / per_img_masked)
    print(f"\nppf-masked: {1000 * t_masked / n_inst:.0f} ms per instance, {per_img_masked:.2f} s per image"
          f"\nppf-full:   {per_img_full:.1f} s per image (same {len(frames)} frames)"
          f"\nfull / masked: {per_img_full / per_img_masked:.0f}x   (torch threads: {torch.get_num_threads()})")


def test_voting_time_against_scene_points(benchmark, dataset, frames):
    """Votes of one object against growing windows of one frame: how time grows with scene points."""
    from posekit.plugins.pose.ppf.model import voxel_downsample_index
    from posekit.plugins.pose.ppf.scene import organised_cloud
    from posekit.plugins.pose.ppf.voting import vote

    frame = frames[0][0]
    model = next(iter(dataset.models().values()))
    ppm = PPFModel.build(model, PPFParams(skip_planar_deg=12.0))
    cloud = organised_cloud(torch.from_numpy(np.array(frame.depth)), frame.camera)
    pts, nrm = cloud.points[cloud.valid], cloud.normals[cloud.valid]
    keep = voxel_downsample_index(pts, nrm, ppm.step)
    pts, nrm = pts[keep], nrm[keep]
    order = torch.argsort((pts[:, :2] - pts[:, :2].mean(0)).norm(dim=1))  # growing discs around the centre
    rows = []

    def sweep():
        rows.clear()
        for n in (500, 1000, 2000, 4000, 8000, len(pts)):
            sub = order[: min(n, len(pts))]
            refs = torch.arange(0, len(sub), 5)
            t0 = time.perf_counter()
            vote(ppm, pts[sub], nrm[sub], refs)
            rows.append((len(sub), len(refs), time.perf_counter() - t0))

    benchmark.pedantic(sweep, rounds=1, iterations=1)
    print("\nscene points  reference points  vote time [s]")
    for n, r, t in rows:
        print(f"{n:>12}  {r:>16}  {t:>13.3f}")
    benchmark.extra_info["table"] = rows
