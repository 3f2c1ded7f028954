"""The ``featurepoint`` verifier on scenes rendered here with posekit.render.Renderer."""
from __future__ import annotations

import numpy as np
import pytest

from posekit.errors import PluginError, RegistryError
from posekit.manager import get_plugin, list_plugins
from posekit.plugins.verifiers.defaults import FEATUREPOINT_DEFAULTS
from posekit.plugins.verifiers.featurepoint import FeaturePointVerifier
from posekit.registry import Registry
from posekit.testing import VerifierContract, box_model
from posekit.types import Mesh, ObjectModel, Pose

from .scenes import (
    CAN_STEP_DEG,
    about_z,
    base_pose,
    can_model,
    cylinder,
    hypothesis,
    label_texture,
    render_scene,
    rotation_error_deg,
)

Z_MM = 560.0  # the can is ~80 x 100 px: enough label for the detectors, quick to check


class TestFeaturePointContract(VerifierContract):
    @pytest.fixture
    def verifier(self):
        return get_plugin("verifier", "featurepoint")


def _flip_x() -> np.ndarray:
    return np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.mark.parametrize(("detector", "true_sym"), [
    ("sift", about_z(97.0)),  # between two 5-degree samples
    ("sift", _flip_x() @ about_z(212.0)),  # upside down and turned
    ("orb", about_z(33.0)),
])
def test_textured_cylinder_resolved_within_the_sampling_step(detector, true_sym):
    model = can_model()
    wrong = base_pose(Z_MM)  # what depth-only voting may return: the right silhouette, the wrong label
    truth = Pose.from_matrix(wrong.matrix @ true_sym)
    frame, mask = render_scene(model, truth)
    assert rotation_error_deg(wrong.R, truth.R) > 30.0
    verifier = get_plugin("verifier", "featurepoint", detector=detector)
    hyp = hypothesis(model, wrong, mask)
    (out,) = verifier.verify(frame, [hyp], {model.obj_id: model})
    assert rotation_error_deg(out.pose.R, truth.R) <= CAN_STEP_DEG + 0.5
    np.testing.assert_allclose(out.pose.t, truth.t, atol=1.0)  # symmetries about the centre keep it
    assert out.score == hyp.score and out.detection is hyp.detection
    assert verifier.stats["changed"] == 1


def test_correct_pose_is_kept():
    model = can_model()
    truth = base_pose(Z_MM)
    frame, mask = render_scene(model, truth)
    verifier = get_plugin("verifier", "featurepoint")
    (out,) = verifier.verify(frame, [hypothesis(model, truth, mask)], {model.obj_id: model})
    np.testing.assert_allclose(out.pose.matrix, truth.matrix, atol=1e-9)
    assert verifier.stats["kept"] == 1


def _asymmetric_mesh() -> Mesh:
    """The textured cylinder with a wedge cut off one side: no rotation maps it onto itself."""
    mesh = cylinder(texture=label_texture())
    v = mesh.vertices.copy()
    cut = v[:, 0] > 18.0
    v[cut, 0] = 18.0 + (v[cut, 0] - 18.0) * 0.2 + 0.15 * (v[cut, 2] + 40.0)
    return Mesh(v, mesh.faces, uv=mesh.uv, texture=mesh.texture)


@pytest.mark.parametrize("declared", [False, True])
def test_object_without_symmetries_is_untouched(declared):
    mesh = _asymmetric_mesh()
    geo = np.eye(4)[None] if declared else None  # declared: identity only; else found from the mesh
    model = ObjectModel(3, mesh, 100.0, geometric_symmetries=geo)
    truth = base_pose(Z_MM)
    frame, mask = render_scene(model, truth)
    wrong = Pose.from_matrix(truth.matrix @ about_z(90.0))  # texture would say otherwise: it must not be asked
    verifier = get_plugin("verifier", "featurepoint")
    hyp = hypothesis(model, wrong, mask)
    (out,) = verifier.verify(frame, [hyp], {model.obj_id: model})
    assert out is hyp
    assert verifier.stats["no symmetry"] == 1


@pytest.mark.parametrize("colour", [None, (170, 120, 60)])
def test_textureless_symmetric_object_keeps_its_input_pose(colour):
    # None: no texture, no vertex colours; a colour: rendered, but one flat colour gives no evidence.
    model = can_model(mesh=cylinder(colour=colour))
    wrong = base_pose(Z_MM)
    frame, mask = render_scene(model, Pose.from_matrix(wrong.matrix @ about_z(97.0)))
    verifier = get_plugin("verifier", "featurepoint")
    hyp = hypothesis(model, wrong, mask)
    (out,) = verifier.verify(frame, [hyp], {model.obj_id: model})
    np.testing.assert_allclose(out.pose.matrix, wrong.matrix, atol=1e-12)
    expected = "no texture" if colour is None else ("too few keypoints", "kept")
    assert any(verifier.stats[k] == 1 for k in np.atleast_1d(expected))


def test_symmetries_are_found_from_the_mesh_when_not_declared():
    model = can_model(geometric=False)  # geometric_symmetries None: the verifier finds them
    verifier = get_plugin("verifier", "featurepoint")
    prep = verifier._prep(model)
    assert prep.candidates is not None
    # continuous about z every 5 degrees, times the flip: 72 x 2 proper rotations
    assert len(prep.candidates.transforms) == 144
    assert verifier._prep(model) is prep  # per-object work is cached


def test_several_hypotheses_one_output_each_in_order():
    model = can_model()
    box = box_model(2)
    wrong = base_pose(Z_MM)
    frame, mask = render_scene(model, Pose.from_matrix(wrong.matrix @ about_z(140.0)))
    hyps = [hypothesis(model, wrong, mask), hypothesis(box, wrong, mask, 0.3)]
    out = get_plugin("verifier", "featurepoint").verify(frame, hyps, {1: model})  # no model 2: passes
    assert [h.obj_id for h in out] == [1, 2] and out[1] is hyps[1]
    assert rotation_error_deg(out[0].pose.R, (wrong.matrix @ about_z(140.0))[:3, :3]) <= CAN_STEP_DEG + 0.5


def test_only_the_best_hypotheses_of_an_object_are_resolved():
    model = can_model()
    wrong = base_pose(Z_MM)
    truth = Pose.from_matrix(wrong.matrix @ about_z(140.0))
    frame, mask = render_scene(model, truth)
    hyps = [hypothesis(model, wrong, mask, 0.2), hypothesis(model, wrong, mask, 0.9)]
    verifier = get_plugin("verifier", "featurepoint", max_per_object=1)
    low, high = verifier.verify(frame, hyps, {1: model})
    assert low is hyps[0]  # below the best of its object: passed as it came
    assert rotation_error_deg(high.pose.R, truth.R) <= CAN_STEP_DEG + 0.5
    assert verifier.stats["below the best of its object"] == 1 and verifier.stats["changed"] == 1


def test_only_n_per_instance_of_an_object_are_resolved():
    import dataclasses

    box = box_model(2)
    frame, mask = render_scene(box, base_pose(Z_MM))
    hyps = [hypothesis(box, base_pose(Z_MM), mask, s) for s in (0.2, 0.9, 0.5, 0.7, 0.3)]
    for per_instance, counts, below in [(1, {2: 2}, 3), (0, {2: 2}, 2), (1, {}, 2), (1, {5: 1}, 2), (2, {2: 1}, 3)]:
        verifier = get_plugin("verifier", "featurepoint", verify_per_instance=per_instance)  # max_per_object 3
        out = verifier.verify(dataclasses.replace(frame, instances=counts), hyps, {2: box})
        assert verifier.stats["below the best of its object"] == below, (per_instance, counts)
        assert len(out) == len(hyps) and all(o.score == h.score for o, h in zip(out, hyps))
    assert FEATUREPOINT_DEFAULTS["verify_per_instance"] == 1
    verifier = get_plugin("verifier", "featurepoint", verify_per_instance=1, max_per_object=0)
    chosen = verifier._chosen(dataclasses.replace(frame, instances={2: 2}), hyps)
    assert chosen == {1, 3}  # the best two scores, 0.9 and 0.7


@pytest.mark.parametrize(("key", "value"), [("detector", "surf"), ("matching", "nearest"), ("ratio", 1.5),
                                            ("guided_ratio", 0.0), ("min_matches", 0), ("max_symmetries", 0),
                                            ("max_per_object", -1), ("verify_per_instance", -1)])
def test_bad_parameters_name_the_parameter(key, value):
    with pytest.raises(PluginError, match=key if key != "detector" else "surf"):
        FeaturePointVerifier(**{key: value})


def test_registered_and_selectable_in_the_registry(tmp_path):
    record = {r.name: r for r in list_plugins("verifier")}["featurepoint"]
    assert record.defaults == FEATUREPOINT_DEFAULTS
    path = tmp_path / "registry.toml"
    path.write_text('[datasets.ycbv]\ndetector = "oracle"\npose = "ppf-masked"\nverifier = "featurepoint"\n'
                    '[datasets.ycbv.params.verifier]\ndetector = "orb"\n')
    combo = Registry.load(path).combination_for("ycbv")
    assert combo.verifier == "featurepoint" and combo.params_for("verifier") == {"detector": "orb"}
    verifier = get_plugin("verifier", combo.verifier, **combo.params_for("verifier"))
    assert isinstance(verifier, FeaturePointVerifier) and verifier.params["detector"] == "orb"
    path.write_text(path.read_text() + "no_such_parameter = 1\n")
    with pytest.raises(RegistryError):
        Registry.load(path)


def test_symmetries_the_texture_keeps_are_not_resolved():
    # a plain can: its evaluation symmetries are the geometric ones, so any of its poses is right
    plain = can_model(mesh=cylinder(colour=(170, 120, 60)))
    model = ObjectModel(1, plain.mesh, plain.diameter, symmetries=plain.geometric_symmetries,
                        geometric_symmetries=plain.geometric_symmetries)
    wrong = base_pose(Z_MM)
    frame, mask = render_scene(model, Pose.from_matrix(wrong.matrix @ about_z(97.0)))
    verifier = get_plugin("verifier", "featurepoint")
    hyp = hypothesis(model, wrong, mask)
    assert verifier.verify(frame, [hyp], {1: model})[0] is hyp
    assert verifier.stats["texture keeps the symmetries"] == 1


def test_akaze_is_used_where_opencv_has_it():
    import cv2

    if hasattr(cv2, "AKAZE_create"):
        assert FeaturePointVerifier(detector="akaze").params["detector"] == "akaze"
    else:  # OpenCV 5 moved AKAZE to the contrib modules: the error says which detectors there are
        with pytest.raises(PluginError, match="not in this OpenCV build.*sift, orb"):
            FeaturePointVerifier(detector="akaze")


def test_threads_resolve_like_one_thread():
    """Hypotheses resolved side by side (a detector per worker thread) come out as resolved one by one."""
    model = can_model()
    wrong = base_pose(Z_MM)
    truths = [Pose.from_matrix(wrong.matrix @ about_z(a)) for a in (97.0, 212.0)]
    frame, mask = render_scene(model, truths[0])
    hyps = [hypothesis(model, wrong, mask), hypothesis(model, Pose.from_matrix(wrong.matrix @ about_z(40.0)), mask)]
    one = get_plugin("verifier", "featurepoint", threads=1).verify(frame, hyps, {model.obj_id: model})
    two_verifier = get_plugin("verifier", "featurepoint", threads=2)
    two = two_verifier.verify(frame, hyps, {model.obj_id: model})
    assert len(one) == len(two) == 2
    for a, b in zip(one, two):
        np.testing.assert_allclose(a.pose.matrix, b.pose.matrix, atol=1e-9)
    assert sum(two_verifier.stats.values()) == 2


def test_renders_cast_in_the_region_only_score_as_the_whole_crop(monkeypatch):
    """The evidence reads a render only in (and within the blur of) the detection region: casting only there
    (``EvidenceScorer.cast_area``) changes no score, whether the database or the renders decide."""
    from posekit.plugins.verifiers import evidence

    model = can_model()
    wrong = base_pose(Z_MM)
    truth = Pose.from_matrix(wrong.matrix @ about_z(97.0))
    frame, mask = render_scene(model, truth)
    cols = np.flatnonzero(mask.any(axis=0))
    mask[:, : cols[len(cols) // 4]] = False  # the left quarter hidden, as by an occluder
    hyp = hypothesis(model, wrong, mask)
    calls = []
    real_score = evidence.EvidenceScorer.score

    def recording(self, crop, scene, renders, pose, transforms, render_ids, scored, K, tol, mk, hard, soft, *a):
        ok = real_score(self, crop, scene, renders, pose, transforms, render_ids, scored, K, tol, mk, hard, soft, *a)
        calls.append((ok, renders.hit.sum(), hard.copy(), soft.copy()))
        return ok

    monkeypatch.setattr(evidence.EvidenceScorer, "score", recording)
    runs = {}
    for name in ("region", "everything"):
        if name == "everything":
            monkeypatch.setattr(evidence.EvidenceScorer, "cast_area", lambda self, crop: None)
        for views in (48, 0):
            calls.clear()
            verifier = get_plugin("verifier", "featurepoint", views=views)
            (out,) = verifier.verify(frame, [hyp], {model.obj_id: model})
            runs[name, views] = (out.pose.matrix, list(calls))
    for views in (48, 0):
        (pose_a, calls_a), (pose_b, calls_b) = runs["region", views], runs["everything", views]
        np.testing.assert_array_equal(pose_a, pose_b)
        assert len(calls_a) == len(calls_b) > 0
        for (ok_a, hits_a, hard_a, soft_a), (ok_b, hits_b, hard_b, soft_b) in zip(calls_a, calls_b):
            assert ok_a == ok_b and hits_a < hits_b  # fewer pixels cast, the same evidence
            np.testing.assert_array_equal(hard_a, hard_b)
            np.testing.assert_array_equal(soft_a, soft_b)


@pytest.mark.parametrize("n, binary", [(1, False), (2, False), (7, False), (8, False), (9, True)])
def test_median_to_others_is_each_descriptors_median_distance_to_the_rest(n, binary):
    from posekit.plugins.verifiers.evidence import _median_to_others

    rng = np.random.default_rng(n)
    desc = rng.integers(0, 256, (n, 32 if binary else 128)).astype(np.uint8 if binary else np.float32)
    got = _median_to_others(desc, binary)
    if n == 1:
        assert got.tolist() == [np.inf]
        return
    for i in range(n):  # by hand: the distances to the n - 1 others, sorted, the middle one (or two)
        others = [j for j in range(n) if j != i]
        if binary:
            d = sorted(int(np.unpackbits(desc[i] ^ desc[j]).sum()) for j in others)
        else:
            d = sorted(float(np.linalg.norm(desc[i].astype(np.float64) - desc[j])) for j in others)
        m = len(d) // 2
        want = d[m] if len(d) % 2 else (d[m - 1] + d[m]) / 2
        assert got[i] == pytest.approx(want, rel=1e-5)
