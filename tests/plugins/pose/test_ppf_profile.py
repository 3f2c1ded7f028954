"""plugins/pose/ppf/profile.py: the per-stage profile of both variants (and a verifier after ppf-masked)."""
from posekit.datasets import BopDataset
from posekit.plugins.pose.ppf.profile import STAGES, format_profile, profile_split


def test_profile_times_every_stage_of_both_variants_and_the_verifier(tiny_lmo):
    split = BopDataset(tiny_lmo).split("test")
    profile = profile_split(tiny_lmo, limit=2, variants=("masked", "full"), verifier="featurepoint",
                            full_params={"ref_stride": 80})
    assert set(profile.images) == {"masked", "full"}
    for variant, images in profile.images.items():
        assert [im.key for im in images] == split.target_keys()[:2]
        for im in images:
            assert im.seconds > 0 and im.instances >= 1
            assert all(v >= 0 for v in im.stages.values())
            assert {"cloud", "vote", "cluster"} <= set(im.stages) <= set(STAGES) | {
                "verifier render", "verifier evidence", "verifier prep"}
    # ppf-full searches each target object of the image once
    targets = {}
    for t in split.targets():
        targets.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
    assert [im.instances for im in profile.images["full"]] == [len(targets[k]) for k in split.target_keys()[:2]]
    text = format_profile(profile, slowest=1)
    assert "PPF profile: lmo-like, 2 images" in text
    assert "masked: per image" in text and "full: per instance" in text
