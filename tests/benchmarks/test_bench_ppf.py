"""How fast PPF voting is: model build, the per-stage profile of both variants, masked vs full, scaling.

Run with ``make bench``. Both estimators run on the same frames of synthetic
640x480 test splits (lmo-like: clutter on a table that fills most of the view;
icbin-like: a bin of many instances) in one process. Printed: the per-stage
table of both variants, each variant's per-image and per-instance times with
their spread, the 5 slowest images with their stage times (the long tail),
the full/masked ratio, the model build time per object, the voting time
against the number of scene points, and ppf-full's main knobs' AR against
time. Timings are wall-clock seconds of this process at its torch thread
count; on a shared machine they are only comparable within one run.
"""
import time

import numpy as np
import pytest
import torch

from posekit.datasets import BopDataset
from posekit.plugins.pose.ppf.estimator import PPFFull, PPFMasked
from posekit.plugins.pose.ppf.model import PPFModel, PPFParams
from posekit.plugins.pose.ppf.profile import format_profile, profile_split

pytestmark = pytest.mark.usefixtures("private_cache")

PROFILES = {"lmo-like": 4, "icbin-like": 2}  # test images per profile


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    from posekit.synth import SplitSize, generate

    out = {}
    for name, n in PROFILES.items():
        root = tmp_path_factory.mktemp("bench-ppf") / name
        generate(name, root, seed=1, sizes={"test": SplitSize(1, n)}, progress=False)
        out[name] = BopDataset(root)
    return out


def test_model_build_per_object(benchmark, datasets):
    models = list(datasets["lmo-like"].models().values())
    times = []

    def build_all():
        times.clear()
        for m in models:
            t0 = time.perf_counter()
            PPFModel.build(m, PPFParams(skip_planar_deg=12.0), use_cache=False)
            times.append(time.perf_counter() - t0)

    benchmark.pedantic(build_all, rounds=1, iterations=1)
    benchmark.extra_info["seconds_per_object"] = times
    print(f"\nPPF model build (lmo-like, {len(models)} objects): mean {np.mean(times):.2f} s, "
          f"max {np.max(times):.2f} s per object")


@pytest.mark.parametrize("profile", list(PROFILES))
def test_stage_profile_both_variants(benchmark, datasets, profile):
    """The per-stage table of ppf-masked (true masks) and ppf-full (defaults) on the same frames."""
    ds = datasets[profile]
    holder = {}

    def run():
        holder["p"] = profile_split(ds, "test", variants=("masked", "full"))

    benchmark.pedantic(run, rounds=1, iterations=1)
    prof = holder["p"]
    print(f"\n{format_profile(prof, slowest=5)}")
    masked = sum(im.seconds for im in prof.images["masked"])
    full = sum(im.seconds for im in prof.images["full"])
    n_inst = sum(im.instances for im in prof.images["masked"])
    benchmark.extra_info.update(masked_s_per_image=masked / len(prof.images["masked"]),
                                masked_s_per_instance=masked / max(1, n_inst),
                                full_s_per_image=full / len(prof.images["full"]), ratio=full / max(masked, 1e-9))
    print(f"full / masked per image: {full / max(masked, 1e-9):.1f}x")


def test_baseline_knobs_ar_against_time(benchmark, datasets):
    """ppf-full's main knobs, one at a time, on the lmo-like frames: AR and time against the defaults (the
    README's table, on the demo's data, comes from the same sweep: ``python -m posekit.plugins.pose.ppf.knobs``)."""
    from posekit.plugins.pose.ppf.knobs import format_sweep, sweep

    holder = {}

    def run():
        holder["s"] = sweep(datasets["lmo-like"], variant="full",
                            knobs={"ref_stride": [20, 80], "sample_step": [0.06], "max_partners": [2000]})

    benchmark.pedantic(run, rounds=1, iterations=1)
    settings = holder["s"]
    print(f"\n{format_sweep(settings, 'lmo-like (bench)', 'full')}")
    benchmark.extra_info.update({s.label: {"ar": s.ar, "s_per_image": float(np.median(s.seconds)),
                                           "ratio": float(np.median(s.ratios))} for s in settings})


@pytest.mark.parametrize("profile", list(PROFILES))
def test_compiled_kernels_against_torch(benchmark, datasets, profile):
    """ppf-masked (true masks) with the compiled CPU kernels ("auto") and with torch code only, same frames:
    seconds per stage and per instance, and AR (BOP19) of each."""
    from posekit.plugins.pose.ppf.profile import STAGES

    ds = datasets[profile]
    held = {}

    def run():
        for kernels in ("torch", "auto"):
            held[kernels] = profile_split(ds, "test", variants=("masked",), masked_params={"kernels": kernels})

    benchmark.pedantic(run, rounds=1, iterations=1)
    from posekit.metrics import evaluate

    n_img = len(held["auto"].images["masked"])
    print(f"\nppf-masked on {profile} ({n_img} images): s per image by stage")
    print(f"{'stage':<10}" + "".join(f"{k:>10}" for k in ("torch", "auto")))
    for stage in STAGES:
        vals = [sum(im.stages.get(stage, 0.0) for im in held[k].images["masked"]) / n_img for k in ("torch", "auto")]
        print(f"{stage:<10}" + "".join(f"{v:>10.4f}" for v in vals))
    for k in ("torch", "auto"):
        ims = held[k].images["masked"]
        per_inst = [im.seconds / im.instances for im in ims if im.instances]
        ar = evaluate(ds, "test", held[k].rows["masked"], progress=False).ar
        print(f"{k:<6} s/image {np.median([im.seconds for im in ims]):.3f} (max {max(im.seconds for im in ims):.3f}), "
              f"ms/instance median {1000 * np.median(per_inst):.1f}, AR {ar:.3f}")
        benchmark.extra_info[f"{k}_s_per_instance"] = float(np.median(per_inst))


def test_voting_time_against_scene_points(benchmark, datasets):
    """Votes of one object against growing windows of one frame: how time grows with scene points."""
    from posekit.plugins.pose.ppf.model import voxel_downsample_index
    from posekit.plugins.pose.ppf.scene import organised_cloud
    from posekit.plugins.pose.ppf.voting import vote

    ds = datasets["lmo-like"]
    split = ds.split("test")
    frame = split.frame(*split.target_keys()[0])
    model = next(iter(ds.models().values()))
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


def test_one_image_on_two_threads(benchmark, datasets):
    """One image at a time, its searches side by side on 2 threads against 1 (the local executor's case)."""
    ds = datasets["lmo-like"]
    split = ds.split("test")
    key = split.target_keys()[0]
    frame = split.frame(*key)
    models = ds.models()
    dets = [d for d in (split.gt(*key)) if d.visib_fract >= 0.0]
    from posekit.types import Detection

    dets = [Detection.from_mask(g.obj_id, 1.0, split.mask(*key, g.gt_index)) for g in dets]
    dets = [d for d in dets if d.mask.any()]
    rows = []

    def run():
        rows.clear()
        for cls, arg in ((PPFMasked, dets), (PPFFull, None)):
            for threads in (1, 2):
                est = cls(threads=threads)
                for m in models.values():
                    est.model_for(m)
                est.estimate(frame, arg, models)  # warm
                t0 = time.perf_counter()
                est.estimate(frame, arg, models)
                rows.append((cls.name, threads, time.perf_counter() - t0))

    benchmark.pedantic(run, rounds=1, iterations=1)
    print("\nestimator    threads  seconds (one lmo-like image)")
    for name, th, t in rows:
        print(f"{name:<12} {th:>7}  {t:>8.3f}")
    benchmark.extra_info["table"] = rows


def test_render_raster_against_ray_cast(benchmark, datasets):
    """The final scoring's renders: the compiled z-buffer against open3d's ray cast, on the same windows
    (each model at 60 random poses 500-1000 mm away, three poses a call as a search renders them)."""
    from posekit.plugins.pose.ppf.kernels import available
    from posekit.plugins.pose.ppf.refine import _window_step, rasterise

    if not available():
        pytest.skip("numba does not import here")
    from posekit.plugins.pose.ppf._numba import window_rays
    from posekit.render import ModelRaycaster
    from posekit.types import Pose
    from tests.plugins.pose.conftest import rot

    ds = datasets["lmo-like"]
    split = ds.split("test")
    cam = split.frame(*split.image_keys()[0]).camera
    rng = np.random.default_rng(0)
    rows = []

    def run():
        rows.clear()
        for obj_id, model in sorted(split.models.items()):
            rc = ModelRaycaster({1: model.mesh})
            rc.warm(1)
            poses = [Pose(rot(rng.normal(size=3), rng.uniform(0, 360)),
                          np.array([rng.uniform(-100, 100), rng.uniform(-80, 80), rng.uniform(500, 1000)]))
                     for _ in range(60)]
            wins = [rc.window(1, p, cam) for p in poses]
            keep = [i for i, w in enumerate(wins) if w is not None]
            poses, wins = [poses[i] for i in keep], [wins[i] for i in keep]
            steps = [_window_step(w, 1, 16384) for w in wins]
            times = {}
            for how in ("ray cast", "raster"):
                rasterise(rc, 1, poses[:3], np.asarray(wins[:3], np.int64), np.asarray(steps[:3], np.int64), cam)
                t0 = time.perf_counter()
                for at in range(0, len(poses), 3):
                    sl = slice(at, at + 3)
                    if how == "raster":
                        rasterise(rc, 1, poses[sl], np.asarray(wins[sl], np.int64), np.asarray(steps[sl], np.int64),
                                  cam)
                    else:  # the rays of every pose in one cast, as the kernels made them before
                        R = np.stack([p.R for p in poses[sl]])
                        t = np.stack([p.t for p in poses[sl]])
                        rays = window_rays(np.asarray(wins[sl], np.int64), np.asarray(steps[sl], np.int64),
                                           R.astype(np.float32), (-np.einsum("pji,pj->pi", R, t)).astype(np.float32),
                                           *(np.float32(v) for v in (cam.fx, cam.fy, cam.cx, cam.cy)))
                        rc.cast(1, rays, len(R))
                times[how] = (time.perf_counter() - t0) / len(poses)
            pixels = np.mean([(w[2] - w[0]) * (w[3] - w[1]) / s ** 2 for w, s in zip(wins, steps)])
            rows.append((obj_id, len(model.mesh.faces), rc.closed(1), pixels, times["ray cast"], times["raster"]))

    benchmark.pedantic(run, rounds=1, iterations=1)
    print("\nrenders of the final scoring, ms per pose (lmo-like models)")
    print(f"{'obj':>4} {'faces':>6} {'closed':>7} {'pixels':>7} {'ray cast':>9} {'raster':>8} {'ratio':>6}")
    for obj_id, faces, closed, pixels, cast, raster in rows:
        print(f"{obj_id:>4} {faces:>6} {str(closed):>7} {pixels:>7.0f} {1000 * cast:>9.3f} {1000 * raster:>8.3f} "
              f"{cast / raster:>6.1f}")
    benchmark.extra_info["raster_speedup_median"] = float(np.median([r[4] / r[5] for r in rows]))
