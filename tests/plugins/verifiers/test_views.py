"""The featurepoint verifier's keypoint database (``views``): geometry, evidence, cache, and the verifier with it."""
from __future__ import annotations

import numpy as np
import pytest

from posekit.manager import get_plugin
from posekit.plugins.verifiers.evidence import EvidenceScorer
from posekit.plugins.verifiers.features import make_detector
from posekit.plugins.verifiers.raycast import TexturedRaycaster
from posekit.plugins.verifiers.symmetry_search import CandidateSet
from posekit.plugins.verifiers.views import ViewDatabase, cache_file, look_at, sphere_directions
from posekit.types import Pose

from .scenes import CAN_STEP_DEG, about_z, base_pose, can_model, cylinder, hypothesis, render_scene, rotation_error_deg

Z_MM = 560.0


def _flip_x() -> np.ndarray:
    return np.diag([1.0, -1.0, -1.0, 1.0])


def _scorer(detector=True) -> EvidenceScorer:
    """The verifier's default evidence settings, with SIFT (or the given detector: None builds nothing)."""
    detector = make_detector("sift", 0, 0.02)[0] if detector is True else detector
    return EvidenceScorer(detector, False, ratio=0.9, guided_ratio=0.7, matching="both", border_px=3, support=0.5,
                          render_blur=0.7)


def _database(model, views: int = 32) -> ViewDatabase:
    return ViewDatabase.build(TexturedRaycaster(model.mesh), _scorer(), model.mesh.vertices, model.diameter,
                              views=views, size=160)


def test_sphere_directions_cover_the_sphere_evenly():
    d = sphere_directions(200)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=0.02)
    # every direction of a fine random set is within ~15 degrees of a lattice direction (4 pi / 200 sr each)
    probe = np.random.default_rng(0).normal(size=(2000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((probe @ d.T).max(axis=1), -1, 1))).max() < 15.0


def test_look_at_puts_the_camera_on_the_direction_looking_at_the_centre():
    centre = np.array([3.0, -2.0, 5.0])
    dirs = sphere_directions(12)
    T = look_at(centre, dirs, 250.0)
    for Tk, d in zip(T, dirs):
        np.testing.assert_allclose(Tk[:3, :3] @ Tk[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(Tk[:3, :3]) == pytest.approx(1.0)
        eye = centre + 250.0 * d
        np.testing.assert_allclose(Tk[:3, :3] @ eye + Tk[:3, 3], 0.0, atol=1e-9)  # the camera's origin
        np.testing.assert_allclose(Tk[:3, :3] @ centre + Tk[:3, 3], [0.0, 0.0, 250.0], atol=1e-9)  # on its axis


def test_database_keypoints_lie_on_the_surface_and_faced_their_camera():
    model = can_model()
    db = _database(model)
    assert len(db) > 200 and db.desc.shape == (len(db), 128)
    r, z = np.hypot(db.points[:, 0], db.points[:, 1]), db.points[:, 2]
    on_side, on_cap = np.abs(r - 30.0) < 1.0, np.abs(np.abs(z) - 40.0) < 1.0
    assert (on_side | on_cap).all()  # the can's radius 30 mm, its caps at +-40 mm (48-gon: within 1 mm)
    normal = np.where(on_side[:, None], np.column_stack([db.points[:, :2] / r[:, None], np.zeros(len(db))]),
                      np.column_stack([np.zeros((len(db), 2)), np.sign(z)]))
    assert ((normal * db.seen_from).sum(axis=1) > 0).all()  # seen from outside: front faces only
    np.testing.assert_allclose(np.linalg.norm(db.seen_from, axis=1), 1.0, atol=1e-9)


@pytest.mark.parametrize("true_sym", [about_z(97.0), _flip_x() @ about_z(212.0), about_z(300.0)])
def test_database_ranks_the_true_symmetric_pose_first(true_sym):
    model = can_model()
    db = _database(model)
    wrong = base_pose(Z_MM)
    truth = Pose.from_matrix(wrong.matrix @ true_sym)
    frame, mask = render_scene(model, truth)
    verifier = get_plugin("verifier", "featurepoint")
    crop = verifier._crop(frame, hypothesis(model, wrong, mask), model)
    scene = verifier._scorer.scene_features(crop)
    cands = CandidateSet.build(model.geometric_symmetries, 24, model.diameter / 2)
    hard, soft = db.score(scene, crop.to_image(scene.pts), wrong.matrix, cands.transforms, frame.camera.K, 5.0,
                          ratio=0.7, binary=False)
    best = int(np.argmax(soft))
    assert rotation_error_deg((wrong.matrix @ cands.transforms[best])[:3, :3], truth.R) <= CAN_STEP_DEG + 0.5
    assert hard[best] >= 10 and soft[best] > 3 * soft[0]  # the wrong label barely supports the input pose


def test_flat_coloured_can_keeps_its_input_pose_with_the_database(tmp_path, monkeypatch):
    # one colour: the only keypoints are where the shading changes (the rim, the facets), alike under every turn
    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path))
    model = can_model(mesh=cylinder(colour=(170, 120, 60)))
    wrong = base_pose(Z_MM)
    frame, mask = render_scene(model, Pose.from_matrix(wrong.matrix @ about_z(97.0)))
    verifier = get_plugin("verifier", "featurepoint", views=16)
    hyp = hypothesis(model, wrong, mask)
    (out,) = verifier.verify(frame, [hyp], {model.obj_id: model})
    np.testing.assert_allclose(out.pose.matrix, wrong.matrix, atol=1e-12)
    assert verifier.stats["kept"] + verifier.stats["too few keypoints"] == 1


def test_database_is_cached_on_disk_and_keyed_by_the_texture(tmp_path, monkeypatch):
    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path))
    model = can_model()
    ray = TexturedRaycaster(model.mesh)
    key = dict(views=8, size=120, render_blur=0.7, border_px=3, support=0.5, ambient=ray.ambient, detector="sift")
    first = ViewDatabase.cached(ray, _scorer(), model.mesh, model.diameter, detector_key="sift", views=8, size=120)
    path = cache_file(model.mesh, model.diameter, key)
    assert path.exists() and path.parent == tmp_path / "views"
    again = ViewDatabase.cached(ray, _scorer(None), model.mesh, model.diameter, detector_key="sift", views=8,
                                size=120)  # no detector:
    np.testing.assert_array_equal(again.points, first.points)  # it must come from the file
    np.testing.assert_array_equal(again.desc, first.desc)
    other = can_model(mesh=cylinder(texture=np.flipud(model.mesh.texture).copy()))
    assert cache_file(other.mesh, model.diameter, key) != path
    assert cache_file(model.mesh, model.diameter, {**key, "views": 9}) != path
    path.write_bytes(b"truncated")  # a broken file is built again, not an error
    rebuilt = ViewDatabase.cached(ray, _scorer(), model.mesh, model.diameter, detector_key="sift", views=8, size=120)
    np.testing.assert_array_equal(rebuilt.points, first.points)


@pytest.mark.parametrize("shortlist", [0, 2])
@pytest.mark.parametrize("true_sym", [about_z(97.0), _flip_x() @ about_z(212.0)])
def test_verifier_with_the_database_resolves_the_can(shortlist, true_sym, tmp_path, monkeypatch):
    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path))
    model = can_model()
    wrong = base_pose(Z_MM)
    truth = Pose.from_matrix(wrong.matrix @ true_sym)
    frame, mask = render_scene(model, truth)
    verifier = get_plugin("verifier", "featurepoint", views=32, shortlist=shortlist)
    hyp = hypothesis(model, wrong, mask)
    (out,) = verifier.verify(frame, [hyp], {model.obj_id: model})
    assert rotation_error_deg(out.pose.R, truth.R) <= CAN_STEP_DEG + 0.5
    assert out.score == hyp.score and out.detection is hyp.detection
    assert verifier.stats["changed"] == 1
    assert verifier.timings["views"] > 0 and ("render" in verifier.timings) == (shortlist > 0)


def test_verifier_with_the_database_keeps_a_correct_pose(tmp_path, monkeypatch):
    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path))
    model = can_model()
    truth = base_pose(Z_MM)
    frame, mask = render_scene(model, truth)
    verifier = get_plugin("verifier", "featurepoint", views=32)
    (out,) = verifier.verify(frame, [hypothesis(model, truth, mask)], {model.obj_id: model})
    np.testing.assert_allclose(out.pose.matrix, truth.matrix, atol=1e-9)
    assert verifier.stats["kept"] == 1


def test_shortlist_suppresses_neighbours_of_picked_poses():
    model = can_model()
    cands = CandidateSet.build(model.geometric_symmetries, 24, model.diameter / 2)
    soft = np.zeros(len(cands.transforms))
    angle = {j: np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
             for j, T in enumerate(cands.transforms)}
    near_id = min((j for j in angle if 0 < angle[j] < 6), key=lambda j: angle[j])  # 5 degrees from the input
    far = max(angle, key=lambda j: angle[j])  # the flip
    soft[near_id], soft[far] = 9.0, 5.0
    neighbour = int(np.argsort(np.linalg.norm(cands.transforms - cands.transforms[far], axis=(1, 2)))[1])
    soft[neighbour] = 4.0
    picks = get_plugin("verifier", "featurepoint")._shortlist(cands, soft, 3)
    assert near_id not in picks  # within the spacing of the input: rendered anyway
    assert list(picks[:1]) == [far] and neighbour not in picks


def test_climb_renders_the_nearest_neighbours_of_the_best_pose(tmp_path, monkeypatch):
    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path))
    model = can_model()
    wrong = base_pose(Z_MM)
    truth = Pose.from_matrix(wrong.matrix @ about_z(97.0))
    frame, mask = render_scene(model, truth)
    verifier = get_plugin("verifier", "featurepoint", views=32, climb=True, shortlist=2)
    rendered = []
    score = verifier._score

    def recording(ctx, cands, render_ids, *args, **kwargs):
        rendered.append([int(j) for j in render_ids])
        return score(ctx, cands, render_ids, *args, **kwargs)

    monkeypatch.setattr(verifier, "_score", recording)
    (out,) = verifier.verify(frame, [hypothesis(model, wrong, mask)], {model.obj_id: model})
    assert rotation_error_deg(out.pose.R, truth.R) <= CAN_STEP_DEG + 0.5
    first, climbs = rendered[0], rendered[1:]
    assert first[0] == 0 and len(first) == 3  # the input and the shortlist's 2
    assert 1 <= len(climbs) <= 3 and all(len(c) == 2 for c in climbs)
    T = verifier._objects[model.obj_id].candidates.transforms
    seen = set(first)
    for ids in climbs:
        assert not seen & set(ids)  # never the same pose twice
        seen |= set(ids)
        for j in ids:  # each a neighbour: one or two of the list's 5-degree steps from a pose rendered before
            step = min(rotation_error_deg(T[j][:3, :3], T[i][:3, :3]) for i in seen - set(ids))
            assert step <= 2 * CAN_STEP_DEG + 0.5


@pytest.mark.parametrize("fallback", [False, True])
def test_fallback_renders_the_representatives_when_the_database_keeps_the_input(fallback, tmp_path, monkeypatch):
    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path))
    model = can_model()
    wrong = base_pose(Z_MM)
    truth = Pose.from_matrix(wrong.matrix @ about_z(140.0))
    frame, mask = render_scene(model, truth)
    # a database without evidence: nothing is shortlisted, so the input is all that is rendered
    monkeypatch.setattr(ViewDatabase, "score", lambda self, scene, img, pose, transforms, *a, **k:
                        (np.zeros(len(transforms), np.int64), np.zeros(len(transforms))))
    verifier = get_plugin("verifier", "featurepoint", views=16, fallback=fallback)
    (out,) = verifier.verify(frame, [hypothesis(model, wrong, mask)], {model.obj_id: model})
    if fallback:
        assert verifier.stats["database undecided"] == 1 and verifier.stats["changed"] == 1
        assert rotation_error_deg(out.pose.R, truth.R) <= CAN_STEP_DEG + 0.5
    else:
        assert verifier.stats["kept"] == 1
        np.testing.assert_allclose(out.pose.matrix, wrong.matrix, atol=1e-12)
        # Only the input was left to render, and it cannot beat itself: nothing is rendered.
        assert verifier.stats["database: no other pose"] == 1 and "render" not in verifier.timings


def test_an_unwritable_cache_warns_and_the_database_still_works(tmp_path, monkeypatch):
    import posekit.plugins.verifiers.views as views

    monkeypatch.setenv("POSEKIT_CACHE", str(tmp_path))

    def refuse(path, content, binary=None):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(views, "atomic_write", refuse)
    model = can_model()
    with pytest.warns(UserWarning, match=r"cannot cache the keypoint database in .*views.*POSEKIT_CACHE"):
        db = ViewDatabase.cached(TexturedRaycaster(model.mesh), _scorer(), model.mesh, model.diameter,
                                 detector_key="sift", views=8, size=120)
    assert len(db) > 0
    assert not list(tmp_path.rglob("*.npz"))


def test_spread_takes_evenly_spaced_indices_or_all():
    from posekit.plugins.verifiers.views import _spread

    assert _spread(5, 511).tolist() == [0, 1, 2, 3, 4]
    assert _spread(11, 3).tolist() == [0, 5, 10]
    got = _spread(4648, 511)
    assert len(got) == 511 and got[0] == 0 and got[-1] == 4647 and (np.diff(got) > 0).all()


def test_squared_distances_are_the_distances_squared():
    from posekit.plugins.verifiers.features import distances

    rng = np.random.default_rng(3)
    a, b = rng.random((5, 128), np.float32) * 100, rng.random((7, 128), np.float32) * 100
    want = np.linalg.norm(a[:, None].astype(np.float64) - b[None], axis=-1)
    np.testing.assert_allclose(distances(a, b, False), want, rtol=1e-4)
    np.testing.assert_allclose(distances(a, b, False, squared=True), want ** 2, rtol=1e-4)
    bits_a, bits_b = rng.integers(0, 256, (5, 32)).astype(np.uint8), rng.integers(0, 256, (7, 32)).astype(np.uint8)
    ham = np.array([[np.unpackbits(x ^ y).sum() for y in bits_b] for x in bits_a])
    np.testing.assert_array_equal(distances(bits_a, bits_b, True, squared=True), ham)  # Hamming stays Hamming


@pytest.mark.parametrize("m", [40, 1500])  # all database keypoints as the reference, or an even spread of 511
def test_database_score_is_the_brute_force_evidence(m):
    from posekit.plugins.verifiers.features import Features
    from posekit.plugins.verifiers.views import REFERENCE_COLUMNS, _spread

    rng = np.random.default_rng(m)
    K = np.array([[500.0, 0, 80], [0, 500.0, 60], [0, 0, 1]])
    points = rng.normal(0, 30, (m, 3))
    pose = np.eye(4)
    pose[2, 3] = 400.0
    transforms = np.stack([np.eye(4), about_z(90.0), about_z(180.0)])
    true = pose @ transforms[1]
    seen = (-true[:3, :3].T @ true[:3, 3])[None] - points  # each seen from the true pose's camera
    seen /= np.linalg.norm(seen, axis=1, keepdims=True)
    desc = rng.random((m, 16), np.float32) * 50
    db = ViewDatabase(points, desc, seen, 8)
    # scene keypoints: 12 database keypoints seen at pose @ transforms[1], descriptors slightly off
    pick = rng.choice(m, 12, replace=False)
    cam = (pose @ transforms[1] @ np.column_stack([points[pick], np.ones(12)]).T).T[:, :3]
    img = (cam @ K.T)[:, :2] / cam[:, 2:3] + rng.normal(0, 0.5, (12, 2))
    scene = Features(img, desc[pick] + rng.normal(0, 1, (12, 16)).astype(np.float32), np.zeros((12, 3)))
    tol, ratio = 5.0, 0.7
    hard, soft = db.score(scene, img, pose, transforms, K, tol, ratio=ratio, binary=False)
    cols = _spread(m, REFERENCE_COLUMNS) if m > REFERENCE_COLUMNS else np.arange(m)
    want = np.zeros((3, 12))
    for i in range(12):  # by hand, one scene keypoint and one candidate at a time
        d = np.linalg.norm(desc.astype(np.float64) - scene.desc[i], axis=1)
        ref = np.median(d[cols])
        for j in range(8):
            n = int(np.argsort(d)[j])
            agree = max(0.0, 1.0 - d[n] / (ratio * ref))
            for c, T in enumerate(transforms):
                p = pose @ T @ np.append(points[n], 1.0)
                err = np.linalg.norm(K[:2, :2] @ (p[:2] / p[2]) + K[:2, 2] - img[i])
                eye = -(pose @ T)[:3, :3].T @ (pose @ T)[:3, 3]
                to_eye = eye - points[n]
                facing = to_eye @ seen[n] / np.linalg.norm(to_eye) >= np.cos(np.radians(50.0))
                if agree > 0 and err < tol and p[2] > 0 and facing:
                    want[c, i] = max(want[c, i], agree * (1.0 - (err / tol) ** 2))
    np.testing.assert_allclose(soft, want.sum(axis=1), rtol=1e-4)
    assert hard.tolist() == (want > 0).sum(axis=1).tolist()
    assert int(np.argmax(soft)) == 1 and hard[1] >= 10


@pytest.mark.parametrize("binary", [False, True])
def test_compiled_database_score_equals_the_numpy_score(binary, monkeypatch):
    # The compiled pass (nearest descriptors, typical distance, projections, best weight per keypoint) against
    # the numpy path on the same random database: the same counts, the soft counts to the last bits.
    from posekit.plugins.verifiers import views
    from posekit.plugins.verifiers.features import Features

    if views._support_kernel() is None:
        pytest.skip("numba does not import here")
    rng = np.random.default_rng(7)
    m, n = 900, 60
    K = np.array([[500.0, 0, 80], [0, 500.0, 60], [0, 0, 1]])
    points = rng.normal(0, 30, (m, 3))
    seen = np.array([0.0, 0.0, -400.0]) - points + rng.normal(0, 150, (m, 3))  # about towards the input's camera
    seen /= np.linalg.norm(seen, axis=1, keepdims=True)
    desc = rng.integers(0, 256, (m, 32)).astype(np.uint8) if binary else rng.random((m, 32), np.float32) * 50
    db = ViewDatabase(points, desc, seen, 8)
    pick = rng.choice(m, n, replace=False)
    pose = np.eye(4)
    pose[2, 3] = 400.0
    transforms = np.stack([about_z(a) for a in range(0, 360, 15)])
    cam = (pose @ np.column_stack([points[pick], np.ones(n)]).T).T[:, :3]
    img = (cam @ K.T)[:, :2] / cam[:, 2:3] + rng.normal(0, 1.0, (n, 2))
    noisy = desc[pick] ^ (rng.random(desc[pick].shape) < 0.02).astype(np.uint8) if binary else \
        desc[pick] + rng.normal(0, 2, desc[pick].shape).astype(np.float32)
    scene = Features(img, noisy, np.zeros((n, 3)))
    got = db.score(scene, img, pose, transforms, K, 6.0, ratio=0.7, binary=binary)
    monkeypatch.setattr(views, "_support_kernel", lambda: None)
    want = db.score(scene, img, pose, transforms, K, 6.0, ratio=0.7, binary=binary)
    assert got[0].tolist() == want[0].tolist() and want[0].max() > 10
    np.testing.assert_allclose(got[1], want[1], rtol=1e-12, atol=1e-12)
