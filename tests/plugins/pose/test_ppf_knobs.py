"""plugins/pose/ppf/knobs.py: the AR-against-time sweep of the PPF knobs (every setting on each image in turn)."""
import itertools

import numpy as np
import pytest

from posekit.datasets import BopDataset
from posekit.metrics import evaluate
from posekit.params import ParamError
from posekit.pipeline import image_targets
from posekit.plugins.pose.ppf import knobs
from posekit.plugins.pose.ppf.estimator import PPFFull, PPFMasked
from posekit.results import ResultRow


def _plain_rows(root, est, keys, masked=False):
    """The estimator run alone on the images: what each of the sweep's settings must reproduce."""
    from posekit.manager import get_plugin

    sp = BopDataset(root).split("test")
    est.setup(sp)
    targets = image_targets(sp)
    oracle = get_plugin("detector", "oracle")
    oracle.setup(sp)
    rows = []
    for key in keys:
        frame = sp.frame(*key)
        models = {o: sp.models[o] for o in targets[key]}
        dets = [d for d in oracle.detect(frame) if d.obj_id in models] if masked else None
        rows += [(key, h.obj_id, h.score, h.pose.R, h.pose.t) for h in est.estimate(frame, dets, models)]
    return rows


def _same(sweep_rows, plain):
    assert len(sweep_rows) == len(plain)
    for r, (key, obj, score, R, t) in zip(sweep_rows, plain):
        assert (r.scene_id, r.im_id, r.obj_id) == (*key, obj)
        assert r.score == pytest.approx(score, abs=1e-9)
        np.testing.assert_allclose(r.R, R, atol=1e-9)
        np.testing.assert_allclose(r.t, t, atol=1e-6)


def test_every_setting_gives_what_its_estimator_gives_alone_with_times_against_the_defaults(tiny_lmo):
    keys = BopDataset(tiny_lmo).split("test").target_keys()[:2]
    ticks = itertools.count()
    settings = knobs.sweep(tiny_lmo, variant="full", knobs={"ref_stride": [120], "max_clusters": [10]},
                           params={"ref_stride": 80}, limit=2, clock=lambda: float(next(ticks)))
    assert [s.label for s in settings] == ["defaults", "ref_stride=120", "max_clusters=10"]
    assert settings[1].params == {"ref_stride": 120} and settings[2].params == {"ref_stride": 80, "max_clusters": 10}
    _same(settings[0].rows, _plain_rows(tiny_lmo, PPFFull(ref_stride=80), keys))
    _same(settings[1].rows, _plain_rows(tiny_lmo, PPFFull(ref_stride=120), keys))
    _same(settings[2].rows, _plain_rows(tiny_lmo, PPFFull(ref_stride=80, max_clusters=10), keys))
    # the counting clock: each estimate() takes one tick, so every image's times and ratios are 1
    for s in settings:
        assert s.seconds == [1.0, 1.0] and s.ratios == [1.0, 1.0]
    # AR is BOP 19's on the same images, from the setting's rows
    ds = BopDataset(tiny_lmo)
    assert settings[1].ar == pytest.approx(evaluate(ds, "test", settings[1].rows, progress=False, keys=keys).ar)
    text = knobs.format_sweep(settings, "lmo-like", "full")
    assert "ppf-full knobs on lmo-like, 2 images" in text
    assert "| ref_stride=120 |" in text and "| defaults |" in text and "1.00x" in text


def test_the_settings_take_turns_starting_an_image(tiny_lmo, monkeypatch):
    order = []
    real = PPFMasked.estimate

    def spy(self, frame, dets, models):
        order.append((frame.im_id, self.params["max_partners"]))
        return real(self, frame, dets, models)

    monkeypatch.setattr(PPFMasked, "estimate", spy)
    keys = BopDataset(tiny_lmo).split("test").target_keys()[:3]
    settings = knobs.sweep(tiny_lmo, variant="masked", knobs={"max_partners": [30, 40]}, limit=3)
    assert [p for _, p in order] == [60, 30, 40, 30, 40, 60, 40, 60, 30]
    assert [i for i, _ in order] == [k[1] for k in keys for _ in range(3)]
    # the masked variant votes in the true masks: the defaults' rows are ppf-masked's with the oracle
    _same(settings[0].rows, _plain_rows(tiny_lmo, PPFMasked(), keys, masked=True))
    assert all(isinstance(r, ResultRow) for s in settings for r in s.rows)


def test_a_bad_knob_is_refused_before_any_image(tiny_lmo, monkeypatch):
    monkeypatch.setattr(PPFFull, "estimate", lambda *a: pytest.fail("an image ran"))
    with pytest.raises(ParamError, match="ref_strid"):
        knobs.sweep(tiny_lmo, knobs={"ref_strid": [3]}, limit=1)
    with pytest.raises(ParamError, match="ref_stride=0"):
        knobs.sweep(tiny_lmo, knobs={"ref_stride": [0]}, limit=1)


def test_parse_knob_reads_json_values():
    assert knobs.parse_knob("ref_stride=10, 20") == ("ref_stride", [10, 20])
    assert knobs.parse_knob("sample_step=0.06") == ("sample_step", [0.06])
    assert knobs.parse_knob("remove_plane=true,false") == ("remove_plane", [True, False])
    assert knobs.parse_knob("kernels=torch") == ("kernels", ["torch"])
    for bad in ("ref_stride", "=1,2", "ref_stride="):
        with pytest.raises(ValueError, match="KEY=V1,V2"):
            knobs.parse_knob(bad)


def test_the_command_prints_the_table_and_writes_json(tiny_lmo, tmp_path, capsys):
    out = tmp_path / "k.json"
    knobs.main(["--dataset", str(tiny_lmo), "--limit", "1", "--param", "ref_stride=80", "--knob", "ref_stride=120",
                "--json", str(out)])
    text = capsys.readouterr().out
    assert "| ref_stride=120 |" in text
    import json

    got = json.loads(out.read_text())
    assert [g["setting"] for g in got] == ["defaults", "ref_stride=120"] and len(got[0]["seconds"]) == 1
    with pytest.raises(SystemExit):
        knobs.main(["--dataset", str(tiny_lmo)])  # no --knob


def test_a_bad_frame_is_left_out_for_every_setting_and_the_sweep_goes_on(tiny_lmo, tmp_path, capsys):
    import shutil

    root = tmp_path / "lmo-like"
    shutil.copytree(tiny_lmo, root)
    keys = BopDataset(root).split("test").target_keys()[:2]
    scene, im = keys[0]
    bad = next((root / "test" / f"{scene:06d}" / "depth").glob(f"{im:06d}.*"))
    bad.write_bytes(b"not an image")
    settings = knobs.sweep(root, variant="full", knobs={"ref_stride": [120]}, params={"ref_stride": 80}, limit=2)
    assert f"scene {scene} image {im}: skipped for every setting" in capsys.readouterr().err
    for s in settings:
        assert len(s.seconds) == 1 and {(r.scene_id, r.im_id) for r in s.rows} <= {keys[1]}
    # AR over the image that ran, as if it had been the only one
    ds = BopDataset(root)
    assert settings[0].ar == pytest.approx(evaluate(ds, "test", settings[0].rows, progress=False, keys=[keys[1]]).ar)
    bad2 = next((root / "test" / f"{keys[1][0]:06d}" / "depth").glob(f"{keys[1][1]:06d}.*"))
    bad2.write_bytes(b"not an image either")
    from posekit.errors import DatasetError

    with pytest.raises(DatasetError, match="no test image could be run"):
        knobs.sweep(root, variant="full", knobs={"ref_stride": [120]}, params={"ref_stride": 80}, limit=2)
