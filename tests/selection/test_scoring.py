"""Scoring on validation: mAP of a detector, AR and time per image of its combinations (tiny real data)."""
from __future__ import annotations

import pytest

from posekit.datasets import BopDataset
from posekit.selection.scoring import ComboJob, score_combinations, score_detector, val_split
from tests.training.fixtures import tiny_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.getbasetemp())


def test_val_split_and_detector_map(root):
    dataset = BopDataset(root)
    assert val_split(dataset) == "val"
    assert score_detector(dataset, "val", "oracle", {}) == pytest.approx((1.0, 1.0))


def test_combinations_score_as_a_run_and_eval_do(root, tmp_path):
    from posekit.metrics import evaluate
    from posekit.pipeline import Pipeline
    from posekit.registry import Combination
    from posekit.results import read_results
    from posekit.runner import run_split

    job = ComboJob(str(root), "val", "oracle", {}, "oracle", ("ppf-masked",), ("none", "featurepoint"),
                   work_dir=str(tmp_path / "sel"), quiet=True)
    scores = {r["verifier"]: r for r in score_combinations(None, job)}
    assert set(scores) == {"none", "featurepoint"}
    # The independent route: posekit run's pipeline over the split, then BOP 19 evaluation.
    for verifier, got in scores.items():
        csv = tmp_path / f"oracle-ppf-masked-{verifier}_tiny-val.csv"
        run_split(BopDataset(root), "val", Pipeline(Combination("oracle", "ppf-masked", verifier)), csv,
                  progress=False)
        want = read_results(csv)
        assert got["images"] == 3 and got["skipped"] == 0
        assert got["ar"] == pytest.approx(evaluate(BopDataset(root), "val", want, progress=False).ar, abs=1e-9)
        assert got["ar"] > 0.1
        assert got["time_per_image"] == pytest.approx(sum(got["stage_seconds"].values()))
        assert set(got["stage_seconds"]) == {"detector", "pose", "verifier"}
        rows = read_results(got["results"])
        assert sorted((r.scene_id, r.im_id, r.obj_id, round(r.score, 6)) for r in rows) == \
            sorted((r.scene_id, r.im_id, r.obj_id, round(r.score, 6)) for r in want)
        per_image = {(r.scene_id, r.im_id): r.time for r in rows}
        assert sum(per_image.values()) / 3 == pytest.approx(got["time_per_image"], rel=1e-3)


def test_limit_scores_the_first_images_only(root, tmp_path):
    job = ComboJob(str(root), "val", "oracle", {}, "oracle", ("ppf-masked",), ("none",), limit=1,
                   work_dir=str(tmp_path), quiet=True)
    (got,) = score_combinations(None, job)
    assert got["images"] == 1


def test_a_pose_variant_scores_as_a_run_with_its_parameters_does(root, tmp_path):
    from posekit.pipeline import Pipeline
    from posekit.registry import Combination
    from posekit.results import read_results
    from posekit.runner import run_split

    job = ComboJob(str(root), "val", "oracle", {}, "oracle", ("ppf-masked",), ("none",),
                   pose_params={"ppf-masked": {"mask_dilation": 2}},
                   pose_variants=(("ppf-masked", {"icp": False}),), work_dir=str(tmp_path / "sel"), quiet=True)
    plain, variant = score_combinations(None, job)
    assert (plain["pose_params"], variant["pose_params"]) == ({}, {"icp": False})
    assert plain["results"] != variant["results"]  # each combination its own CSV
    assert "icp-false" in variant["results"]

    def rows(path):
        return sorted((r.scene_id, r.im_id, r.obj_id, round(r.score, 6), tuple(r.t.round(6))) for r in read_results(path))

    # The independent route: posekit run with the variant's parameters on top of the job's own.
    csv = tmp_path / "oracle-noicp_tiny-val.csv"
    run_split(BopDataset(root), "val", Pipeline(Combination("oracle", "ppf-masked", "none",
                                                            params={"pose": {"mask_dilation": 2, "icp": False}})),
              csv, progress=False)
    assert rows(variant["results"]) == rows(csv)
    assert rows(variant["results"]) != rows(plain["results"])  # without ICP the poses are others
