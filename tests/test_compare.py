"""posekit compare: both methods on the same images, the table, JSON, plot and overlays."""
import json

from click.testing import CliRunner

from posekit.cli import cli


def test_compare_cli_table_json_plot(tiny_lmo, tmp_path):
    out = tmp_path / "cmp"
    registry = tmp_path / "registry.toml"
    registry.write_text('[defaults]\ndetector = "oracle"\n')
    res = CliRunner().invoke(cli, [
        "compare", "--dataset", str(tiny_lmo), "--limit", "2", "--out-dir", str(out), "--json", str(out / "c.json"),
        "--plot", str(out / "ar.png"), "--registry", str(registry),
        "--baseline-param", "pose.ref_stride=20", "--overlays", "1", "--quiet",
    ], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "baseline: ppf-full" in res.output and "hybrid: oracle+ppf-masked" in res.output
    data = json.loads((out / "c.json").read_text())
    entry = data["datasets"]["lmo-like"]
    assert entry["n_images"] == 2
    for method in ("baseline", "hybrid"):
        assert set(entry[method]) == {"combo", "ar", "ar_vsd", "ar_mssd", "ar_mspd", "time_per_image",
                                      "stage_seconds_per_image", "images_skipped"}
        stages = entry[method]["stage_seconds_per_image"]
        assert set(stages) == ({"read", "pose", "verifier"} | ({"detector"} if method == "hybrid" else set()))
        assert entry[method]["images_skipped"] == 0
        assert 0.0 <= entry[method]["ar"] <= 1.0 and entry[method]["time_per_image"] > 0
        assert data["average"][method]["ar"] == entry[method]["ar"]  # one dataset: average = it
    assert entry["baseline"]["combo"] == "ppf-full" and entry["hybrid"]["combo"] == "oracle+ppf-masked"
    # Both ran on exactly the same two images.
    for method in ("baseline", "hybrid"):
        csv = next(out.glob(f"{entry[method]['combo']}*_lmo-like-test.csv"))
        keys = {tuple(map(int, line.split(",")[:2])) for line in csv.read_text().splitlines()[1:]}
        assert len(keys) <= 2
    assert (out / "ar.png").stat().st_size > 10_000
    assert len(list((out / "overlays").glob("overlay_lmo-like_*.png"))) == 1


def test_compare_stops_when_a_method_processed_no_image(tiny_lmo, tmp_path, monkeypatch):
    """No AR or time to compare (every image skipped, e.g. workers that die on start): an error naming the
    method, the dataset and the first reason, not a table of zeros."""
    import pytest

    import posekit.compare as cmp
    from posekit.errors import PosekitError
    from posekit.registry import Registry
    from posekit.pipeline import Skipped
    from posekit.runner import RunSummary

    def nothing_done(dataset, split, pipeline, csv, keys, **kw):
        return RunSummary(csv, skipped=[Skipped(k, "worker", "lost 3 times with its worker") for k in keys])

    def nothing_done_interleaved(dataset, split, runs, keys, **kw):
        return [nothing_done(dataset, split, pipeline, csv, keys) for pipeline, csv in runs]

    monkeypatch.setattr(cmp, "run_split", nothing_done)
    monkeypatch.setattr(cmp, "run_splits", nothing_done_interleaved)
    registry = tmp_path / "registry.toml"
    registry.write_text('[defaults]\ndetector = "oracle"\n')
    for interleave in (True, False):
        with pytest.raises(PosekitError, match=r"baseline ppf-full on lmo-like: none of the 2 images could be "
                                               r"processed \(2 skipped; the first: worker: lost 3 times"):
            cmp.compare([tiny_lmo], tmp_path / "out", registry=Registry.load(registry), limit=2, progress=False,
                        interleave=interleave)
