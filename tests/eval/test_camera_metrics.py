"""Camera metrics on hand-built cases with known answers, and ATE/RPE against evo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from merg3r_flow.eval.camera_metrics import (
    accuracy_under,
    pairwise_pose_errors,
    pose_auc,
    trajectory_errors,
)
from merg3r_flow.eval.evaluate import EvalOptions, evaluate
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.geometry.rotations import rotation_about_axis
from merg3r_flow.geometry.sim3 import transform_camera_set
from merg3r_flow.io.reference import Reference


def ring_cameras(n: int = 8, seed: int = 0) -> CameraSet:
    """``n`` cameras on a noisy ring, looking at the origin."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([4 * np.cos(a), 4 * np.sin(a), 0.5 * rng.normal()])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        poses.append(np.concatenate([R, (-R @ c)[:, None]], axis=1))
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    return CameraSet(
        names=[f"{k:03d}.png" for k in range(n)],
        cam_from_world=np.asarray(poses),
        K=np.tile(K, (n, 1, 1)),
        width=[640] * n,
        height=[480] * n,
    )


def line_cameras(n: int = 6) -> CameraSet:
    """``n`` identical orientations with centres on the world x axis."""
    poses = [
        np.concatenate([np.eye(3), -np.array([[float(k), 0.0, 0.0]]).T], axis=1) for k in range(n)
    ]
    return CameraSet(
        names=[f"{k}.jpg" for k in range(n)],
        cam_from_world=np.asarray(poses),
        K=np.tile(np.eye(3), (n, 1, 1)),
        width=[10] * n,
        height=[10] * n,
    )


def rotate_camera(cams: CameraSet, k: int, Q: np.ndarray) -> CameraSet:
    """Rotate camera ``k`` by ``Q`` (in its own frame) keeping its centre."""
    P = cams.cam_from_world.copy()
    C = cams.centers()[k]
    R = Q @ P[k, :, :3]
    P[k] = np.concatenate([R, (-R @ C)[:, None]], axis=1)
    return CameraSet(cams.names, P, cams.K, cams.width, cams.height, cams.distortion)


def test_perfect_prediction() -> None:
    cams = ring_cameras()
    res = evaluate(Reference(cameras=cams), cams)
    assert all(v == 100.0 for v in res.cameras.rra.values())
    assert all(v == 100.0 for v in res.cameras.rta.values())
    assert res.cameras.auc["AUC@30"] == 100.0
    assert res.cameras.trajectory.ate == pytest.approx(0.0, abs=1e-12)
    assert res.registered_fraction == 1.0
    assert res.cameras.num_pairs == 28


def test_pure_similarity_of_the_truth() -> None:
    cams = ring_cameras()
    sim = (
        2.5,
        Rotation.from_euler("xyz", [10, -40, 75], degrees=True).as_matrix(),
        np.array([3.0, -1.0, 7.0]),
    )
    pred = transform_camera_set(cams, sim)
    res = evaluate(Reference(cameras=cams), pred)
    assert all(v == 100.0 for v in res.cameras.rra.values())
    assert all(v == 100.0 for v in res.cameras.rta.values())
    assert res.cameras.auc["AUC@30"] == 100.0
    tr = res.cameras.trajectory
    assert tr.ate == pytest.approx(0.0, abs=1e-9)
    assert tr.rte == pytest.approx(0.0, abs=1e-9)
    assert tr.rre == pytest.approx(0.0, abs=1e-6)
    assert tr.sim3_scale == pytest.approx(1 / 2.5, rel=1e-12)


def test_known_rotation_error_about_the_baseline() -> None:
    # Rotating camera k about the baseline direction changes no relative translation direction,
    # and every pair containing k gets exactly that rotation error.
    n, k, theta = 6, 2, 10.5
    cams = line_cameras(n)
    pred = rotate_camera(cams, k, rotation_about_axis(np.array([1.0, 0, 0]), np.radians(theta)))
    rot, trans = pairwise_pose_errors(cams.cam_from_world, pred.cam_from_world)
    pairs = n * (n - 1) // 2
    assert np.sum(np.isclose(rot, theta, atol=1e-9)) == n - 1
    assert np.sum(rot < 1e-9) == pairs - (n - 1)
    np.testing.assert_allclose(trans, 0.0, atol=1e-7)
    assert accuracy_under(rot, 5.0) == pytest.approx(100.0 * (pairs - (n - 1)) / pairs)
    assert accuracy_under(rot, 15.0) == 100.0
    expected_auc = 100.0 * (10 * (pairs - (n - 1)) / pairs + 20) / 30
    assert pose_auc(rot, trans, 30) == pytest.approx(expected_auc)


def test_known_rotation_error_perpendicular_to_baseline() -> None:
    # About the y axis (perpendicular to the x baseline): pairs (k, j) with k first see their
    # relative translation turned by theta; pairs (j, k) keep it.
    n, k, theta = 6, 2, 10.0
    cams = line_cameras(n)
    pred = rotate_camera(cams, k, rotation_about_axis(np.array([0.0, 1, 0]), np.radians(theta)))
    rot, trans = pairwise_pose_errors(cams.cam_from_world, pred.cam_from_world)
    pairs = n * (n - 1) // 2
    n_first = n - 1 - k  # pairs (k, j) with j > k
    assert np.sum(np.isclose(rot, theta, atol=1e-9)) == n - 1
    assert np.sum(np.isclose(trans, theta, atol=1e-9)) == n_first
    assert np.sum(trans < 1e-7) == pairs - n_first
    res = evaluate(Reference(cameras=cams), pred)
    assert res.cameras.rta["RTA@5"] == pytest.approx(100.0 * (pairs - n_first) / pairs)
    assert res.cameras.rra["RRA@5"] == pytest.approx(100.0 * (pairs - (n - 1)) / pairs)
    assert res.cameras.rra["RRA@15"] == 100.0


def test_translation_sign_ambiguity() -> None:
    cams = line_cameras(3)
    # Mirror the centres through the origin (c -> -c): every relative translation flips.
    P = cams.cam_from_world.copy()
    P[:, :, 3] = -P[:, :, 3]
    flipped = CameraSet(cams.names, P, cams.K, cams.width, cams.height)
    _, amb = pairwise_pose_errors(cams.cam_from_world, flipped.cam_from_world)
    _, signed = pairwise_pose_errors(
        cams.cam_from_world, flipped.cam_from_world, translation_ambiguity=False
    )
    np.testing.assert_allclose(amb, 0.0, atol=1e-7)
    np.testing.assert_allclose(signed, 180.0, atol=1e-7)


def test_unregistered_images_count_as_failures() -> None:
    cams = ring_cameras(8)
    pred = cams.select([n for n in cams.names if n != "003.png"])
    res = evaluate(Reference(cameras=cams), pred)
    pairs = 28
    expected = 100.0 * (pairs - 7) / pairs
    assert res.num_registered == 7
    assert res.registered_fraction == pytest.approx(7 / 8)
    assert res.unregistered == ["003.png"]
    for metrics in (res.cameras.rra, res.cameras.rta):
        assert all(v == pytest.approx(expected) for v in metrics.values())
    assert res.cameras.auc["AUC@30"] == pytest.approx(expected)
    assert res.cameras.trajectory.ate == pytest.approx(0.0, abs=1e-9)
    assert res.cameras.trajectory.num_images == 7


def test_distractors_and_extra_images() -> None:
    cams = ring_cameras(6)
    ref = Reference(cameras=cams.select(list(cams.names[:5])), distractors=("005.png",))
    res = evaluate(ref, cams)
    assert res.num_reference_images == 5
    assert res.num_distractors_registered == 1
    assert res.registered_fraction == 1.0
    res2 = evaluate(Reference(cameras=cams.select(list(cams.names[:5]))), cams)
    assert res2.num_extra == 1


def test_too_few_registered_images_gives_a_note() -> None:
    cams = ring_cameras(5)
    res = evaluate(Reference(cameras=cams), cams.select(list(cams.names[:2])))
    assert res.cameras.trajectory is None
    assert "3 registered" in res.cameras.trajectory_note


def test_auc_matches_histogram_definition() -> None:
    rng = np.random.default_rng(0)
    r = rng.uniform(0, 40, 500)
    t = rng.uniform(0, 40, 500)
    t[:3] = 30.0  # the last bin is closed on the right
    hist, _ = np.histogram(np.maximum(r, t), bins=np.arange(31))
    expected = 100.0 * np.mean(np.cumsum(hist / 500.0))
    assert pose_auc(r, t, 30) == pytest.approx(expected, rel=1e-12)


def _evo_paths(ref_wfc: np.ndarray, pred_wfc: np.ndarray):
    from evo.core.trajectory import PosePath3D

    def se3(a: np.ndarray) -> list[np.ndarray]:
        out = []
        for m in a:
            T = np.eye(4)
            T[:3] = m
            out.append(T)
        return out

    return PosePath3D(poses_se3=se3(ref_wfc)), PosePath3D(poses_se3=se3(pred_wfc))


def test_ate_rpe_match_evo() -> None:
    import copy

    from evo import main_ape, main_rpe
    from evo.core.metrics import PoseRelation, Unit

    cams = ring_cameras(12, seed=3)
    rng = np.random.default_rng(5)
    sim = (0.7, Rotation.random(random_state=4).as_matrix(), rng.normal(size=3))
    pred = transform_camera_set(cams, sim)
    P = pred.cam_from_world.copy()
    for k in range(len(P)):
        Q = Rotation.from_rotvec(rng.normal(scale=0.03, size=3)).as_matrix()
        P[k, :, :3] = Q @ P[k, :, :3]
        P[k, :, 3] += rng.normal(scale=0.05, size=3)
    pred = CameraSet(pred.names, P, pred.K, pred.width, pred.height)
    ref_wfc, pred_wfc = cams.world_from_cam(), pred.world_from_cam()
    mine, _ = trajectory_errors(ref_wfc, pred_wfc)

    ref_path, est_path = _evo_paths(ref_wfc, pred_wfc)
    ape = main_ape.ape(
        copy.deepcopy(ref_path),
        copy.deepcopy(est_path),
        PoseRelation.translation_part,
        align=True,
        correct_scale=True,
    )
    kw = {"delta": 1, "delta_unit": Unit.frames, "align": True, "correct_scale": True}
    rte = main_rpe.rpe(
        copy.deepcopy(ref_path), copy.deepcopy(est_path), PoseRelation.translation_part, **kw
    )
    rre = main_rpe.rpe(
        copy.deepcopy(ref_path), copy.deepcopy(est_path), PoseRelation.rotation_angle_deg, **kw
    )
    assert mine.ate > 1e-3 and mine.rte > 1e-3 and mine.rre > 0.1  # a non-trivial case
    assert mine.ate == pytest.approx(ape.stats["rmse"], rel=1e-6)
    assert mine.ate_mean == pytest.approx(ape.stats["mean"], rel=1e-6)
    assert mine.ate_median == pytest.approx(ape.stats["median"], rel=1e-6)
    assert mine.rte == pytest.approx(rte.stats["rmse"], rel=1e-6)
    assert mine.rre == pytest.approx(rre.stats["rmse"], rel=1e-6)


def test_options_forbid_unknown_fields() -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        EvalOptions(threshold=[5])  # type: ignore[call-arg]


def test_no_metric_depends_on_the_order_of_either_models_images() -> None:
    """A noisy prediction scored against the reference, then with the reference's and the
    prediction's images listed in other orders: every camera metric is the same (the relative
    translation error is not symmetric, so the pair direction must not follow file order)."""
    rng = np.random.default_rng(3)
    ref = ring_cameras(12, seed=1)
    noisy = ref
    for k in range(12):
        noisy = rotate_camera(noisy, k, Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix())
    P = noisy.cam_from_world.copy()
    P[:, :, 3] += rng.normal(0, 0.2, (12, 3))
    pred = CameraSet(noisy.names, P, noisy.K, noisy.width, noisy.height)
    pred = pred.select([n for n in pred.names if n != "005.png"])  # one unregistered

    def score(r: CameraSet, p: CameraSet) -> dict:
        flat: dict = {}
        for key, value in evaluate(Reference(cameras=r), p).cameras.model_dump().items():
            if isinstance(value, dict):
                flat.update({f"{key}.{k}": v for k, v in value.items() if v is not None})
            elif value is not None:
                flat[key] = value
        return flat

    base = score(ref, pred)
    for seed in range(3):
        perm = np.random.default_rng(seed).permutation
        r = ref.select([ref.names[i] for i in perm(len(ref.names))])
        p = pred.select([pred.names[i] for i in perm(len(pred.names))])
        for a, b in ((r, pred), (ref, p), (r, p)):
            assert score(a, b) == pytest.approx(base, rel=1e-9, abs=1e-12)
