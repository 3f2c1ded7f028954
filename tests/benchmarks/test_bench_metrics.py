"""How long the BOP 19 evaluation takes: 1,000 estimates on 100 images of 640x480.

Run with ``make bench``. Also prints the sanity curve of AR against pose noise
(GT poses with added rotation and translation noise).
"""
import numpy as np
import pytest

from posekit.metrics import evaluate
from posekit.metrics.pose_errors import mspd_matrix, mssd_matrix
from posekit.results import ResultRow

from ..metrics._data import CAM, bench_dataset, noisy_pose


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return bench_dataset(tmp_path_factory.mktemp("bench") / "bench", n_images=100, per_object=2)


def noisy_rows(dataset, rot_deg, trans_mm, seed=0):
    rng = np.random.default_rng(seed)
    split = dataset.split("test")
    rows = []
    for sid, im in split.target_keys():
        for g in split.gt(sid, im):
            p = noisy_pose(g.pose, rng, rot_deg, trans_mm)
            rows.append(ResultRow(sid, im, g.obj_id, float(rng.uniform(0.5, 1)), p.R, p.t, 0.1))
    return rows


def test_evaluate_1000_estimates(benchmark, dataset):
    rows = noisy_rows(dataset, 3.0, 3.0)
    assert len(rows) == 1000
    res = benchmark.pedantic(evaluate, args=(dataset, "test", rows), kwargs={"progress": False},
                             rounds=2, iterations=1)
    assert res.n_estimates == 1000 and res.n_targets >= 950
    print(f"\n1,000 estimates: AR {res.ar:.3f} (VSD {res.ar_vsd:.3f}, MSSD {res.ar_mssd:.3f}, MSPD {res.ar_mspd:.3f})")


def test_mssd_mspd_630_symmetries(benchmark, dataset):
    # The cylinder: 630 symmetry transforms, ~2k vertices; 100 estimate-GT pairs.
    model = dataset.models_eval()[2]
    rng = np.random.default_rng(1)
    R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(10)])
    R *= np.sign(np.linalg.det(R))[:, None, None]
    t = rng.normal(size=(10, 3)) * 10 + [0, 0, 700]
    v = model.mesh.vertices.astype(float)

    def both():
        return mssd_matrix(R, t, R, t, v, model.symmetries), mspd_matrix(R, t, R, t, v, model.symmetries, CAM)

    mssd, mspd = benchmark.pedantic(both, rounds=3, iterations=1)
    assert np.allclose(np.diag(mssd), 0) and np.allclose(np.diag(mspd), 0)


NOISE = [(0, 0), (1, 2), (2, 5), (5, 10), (10, 20), (20, 40)]


def test_ar_against_noise(benchmark, dataset):
    def curve():
        return [(r, t, evaluate(dataset, "test", noisy_rows(dataset, r, t, seed=7), progress=False)) for r, t in NOISE]

    results = benchmark.pedantic(curve, rounds=1, iterations=1)
    print("\nrot_deg  trans_mm  AR     AR_VSD  AR_MSSD  AR_MSPD")
    for r, t, res in results:
        print(f"{r:7.0f}  {t:8.0f}  {res.ar:.3f}  {res.ar_vsd:.3f}   {res.ar_mssd:.3f}    {res.ar_mspd:.3f}")
    ars = [res.ar for _, _, res in results]
    assert ars[0] == 1.0
    assert all(a >= b for a, b in zip(ars, ars[1:]))
