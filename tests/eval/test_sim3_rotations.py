"""Sim(3) utilities and rotation angles on cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.geometry.rotations import (
    angle_between_vectors,
    project_to_rotation,
    relative_rotation_angle,
    rotation_about_axis,
    rotation_angle,
)
from merg3r_flow.geometry.sim3 import (
    apply_sim3,
    compose_sim3,
    invert_sim3,
    sim3_from_matrix,
    sim3_to_matrix,
    transform_camera_set,
    transform_poses,
    umeyama,
)


def _random_sim(seed: int) -> tuple[float, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (
        float(rng.uniform(0.3, 3.0)),
        Rotation.random(random_state=seed).as_matrix(),
        rng.normal(size=3),
    )


def test_umeyama_recovers_known_similarity() -> None:
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    s, R, t = _random_sim(1)
    dst = s * src @ R.T + t
    s2, R2, t2 = umeyama(src, dst)
    assert s2 == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)


def test_umeyama_rigid_keeps_unit_scale() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    _, R, t = _random_sim(2)
    s, R2, _ = umeyama(src, 2.0 * src @ R.T + t, with_scale=False)
    assert s == 1.0
    np.testing.assert_allclose(R2, R, atol=1e-10)


def test_umeyama_weights_ignore_outliers() -> None:
    rng = np.random.default_rng(2)
    src = rng.normal(size=(30, 3))
    sim = _random_sim(3)
    dst = apply_sim3(sim, src)
    dst[:5] += rng.normal(scale=10.0, size=(5, 3))  # gross outliers
    w = np.ones(30)
    w[:5] = 0.0
    s, R, t = umeyama(src, dst, w)
    assert s == pytest.approx(sim[0], rel=1e-10)
    np.testing.assert_allclose(R, sim[1], atol=1e-10)
    np.testing.assert_allclose(t, sim[2], atol=1e-10)
    # Unweighted fit is pulled away by the outliers.
    s_u, _, _ = umeyama(src, dst)
    assert abs(s_u - sim[0]) > 1e-3


def test_umeyama_weighted_equals_duplicated_points() -> None:
    rng = np.random.default_rng(3)
    src = rng.normal(size=(10, 3))
    dst = src + rng.normal(scale=0.1, size=(10, 3))
    w = rng.integers(1, 4, size=10).astype(float)
    a = umeyama(src, dst, w)
    b = umeyama(np.repeat(src, w.astype(int), axis=0), np.repeat(dst, w.astype(int), axis=0))
    assert a[0] == pytest.approx(b[0], rel=1e-12)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)
    np.testing.assert_allclose(a[2], b[2], atol=1e-12)


def test_umeyama_reflection_is_not_returned() -> None:
    rng = np.random.default_rng(4)
    src = rng.normal(size=(10, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image
    _, R, _ = umeyama(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("src", "weights"),
    [(np.zeros((5, 3)), None), (np.ones((1, 3)), None), (np.eye(3), np.array([1.0, -1.0, 1.0]))],
)
def test_umeyama_rejects_degenerate_input(src: np.ndarray, weights: np.ndarray | None) -> None:
    with pytest.raises(ValueError):
        umeyama(src, src, weights)


def test_compose_invert_and_matrix_round_trip() -> None:
    a, b = _random_sim(5), _random_sim(6)
    x = np.random.default_rng(7).normal(size=(8, 3))
    np.testing.assert_allclose(
        apply_sim3(compose_sim3(a, b), x), apply_sim3(a, apply_sim3(b, x)), atol=1e-12
    )
    np.testing.assert_allclose(apply_sim3(invert_sim3(a), apply_sim3(a, x)), x, atol=1e-12)
    s, R, t = sim3_from_matrix(sim3_to_matrix(a))
    assert s == pytest.approx(a[0])
    np.testing.assert_allclose(R, a[1], atol=1e-12)
    np.testing.assert_allclose(t, a[2], atol=1e-12)


def test_transform_poses_moves_centres_and_scales_depth() -> None:
    rng = np.random.default_rng(8)
    R = Rotation.random(4, random_state=9).as_matrix()
    t = rng.normal(size=(4, 3))
    cams = CameraSet(
        names=list("abcd"),
        cam_from_world=np.concatenate([R, t[:, :, None]], axis=2),
        K=np.tile(np.eye(3), (4, 1, 1)),
        width=[10] * 4,
        height=[10] * 4,
    )
    sim = _random_sim(10)
    moved = transform_camera_set(cams, sim)
    np.testing.assert_allclose(moved.centers(), apply_sim3(sim, cams.centers()), atol=1e-12)
    X = rng.normal(size=3)
    depth_old = (cams.cam_from_world[0, :, :3] @ X + cams.cam_from_world[0, :, 3])[2]
    P = transform_poses(cams.cam_from_world, sim)[0]
    depth_new = (P[:, :3] @ apply_sim3(sim, X) + P[:, 3])[2]
    assert depth_new == pytest.approx(sim[0] * depth_old)


def test_rotation_angles() -> None:
    axis = np.array([1.0, 2.0, -0.5])
    for angle in (0.0, 1e-9, 0.3, np.pi / 2, 3.0, np.pi):
        R = rotation_about_axis(axis, angle)
        assert rotation_angle(R) == pytest.approx(angle, abs=1e-12)
        np.testing.assert_allclose(
            R, Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix(), atol=1e-12
        )
    Ra = Rotation.random(5, random_state=1).as_matrix()
    Q = rotation_about_axis(np.array([0.0, 0.0, 1.0]), 0.25)
    np.testing.assert_allclose(relative_rotation_angle(Ra, Q @ Ra), 0.25, atol=1e-12)
    noisy = Ra[0] + 1e-3
    assert np.linalg.det(project_to_rotation(noisy)) == pytest.approx(1.0)


def test_angle_between_vectors() -> None:
    a = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    b = np.array([[0.0, 2.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 1e-9, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(
        angle_between_vectors(a, b), [np.pi / 2, np.pi, 1e-9, np.pi / 2], atol=1e-15
    )
    np.testing.assert_allclose(
        angle_between_vectors(a, b, undirected=True), [np.pi / 2, 0.0, 1e-9, np.pi / 2], atol=1e-15
    )
    np.testing.assert_allclose(
        angle_between_vectors(np.array([1.0, 0.0]), np.array([1.0, 1.0])), np.pi / 4, atol=1e-15
    )
