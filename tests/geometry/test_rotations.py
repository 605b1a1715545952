"""The numpy SO(3) primitives of :mod:`merg3r_flow.geometry.rotations`: known answers."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.geometry.rotations import (
    rotation_about_axis,
    rotation_angle,
    skew,
    so3_exp,
    so3_log,
)


def test_skew_is_the_cross_product() -> None:
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(skew(v), [[0.0, -3.0, 2.0], [3.0, 0.0, -1.0], [-2.0, 1.0, 0.0]])
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 4, 5, 3))
    S = skew(a)
    assert S.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", S, b), np.cross(a, b), atol=1e-15)
    np.testing.assert_array_equal(np.swapaxes(S, -1, -2), -S)


def test_exp_of_known_axis_angles() -> None:
    # a quarter turn about z maps x to y (right-hand rule)
    Rz = so3_exp(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(Rz, [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], atol=1e-15)
    # a half turn about x flips y and z
    np.testing.assert_allclose(
        so3_exp(np.array([np.pi, 0.0, 0.0])), np.diag([1.0, -1.0, -1.0]), atol=1e-15
    )
    # a third of a turn about (1, 1, 1) permutes the axes: x -> y -> z -> x
    R = so3_exp(np.full(3, 2 * np.pi / 3 / np.sqrt(3)))
    np.testing.assert_allclose(R, [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], atol=1e-15)
    np.testing.assert_array_equal(so3_exp(np.zeros(3)), np.eye(3))


def test_exp_is_batched_orthonormal_and_fixes_the_axis() -> None:
    rng = np.random.default_rng(1)
    w = rng.normal(size=(2, 3, 3)) * np.array([1e-12, 1e-4, 2.0])[None, :, None]
    R = so3_exp(w)
    assert R.shape == (2, 3, 3, 3)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.einsum("...ij,...j->...i", R, w), w, atol=1e-14)
    np.testing.assert_allclose(rotation_angle(R), np.linalg.norm(w, axis=-1), atol=1e-14)
    # small angles: exp(w) = I + [w]_x to first order
    tiny = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(so3_exp(tiny), np.eye(3) + skew(tiny), atol=1e-17)
    assert so3_exp(np.zeros((0, 3))).shape == (0, 3, 3)
    with pytest.raises(ValueError, match="axis-angle"):
        so3_exp(np.zeros((2, 4)))


def test_log_inverts_exp() -> None:
    rng = np.random.default_rng(2)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-10, 1e-5], rng.uniform(0.0, np.pi - 1e-3, 47)])
    w = axes * angles[:, None]
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-12)
    np.testing.assert_allclose(
        so3_log(so3_exp(w.reshape(5, 10, 3))), w.reshape(5, 10, 3), atol=1e-12
    )
    np.testing.assert_array_equal(so3_log(np.eye(3)), np.zeros(3))
    # a half turn: the axis up to sign, the angle pi
    half = so3_log(np.diag([-1.0, 1.0, -1.0]))
    np.testing.assert_allclose(np.abs(half), [0.0, np.pi, 0.0], atol=1e-12)
    assert so3_log(np.zeros((0, 3, 3))).shape == (0, 3)
    with pytest.raises(ValueError, match="3, 3"):
        so3_log(np.zeros((3, 4)))


def test_rotation_about_axis_is_exp_of_the_scaled_unit_axis() -> None:
    axis = np.array([0.0, 2.0, 0.0])  # not unit: only its direction counts
    np.testing.assert_array_equal(
        rotation_about_axis(axis, 0.7), so3_exp(np.array([0.0, 0.7, 0.0]))
    )
    np.testing.assert_allclose(
        rotation_about_axis(axis, np.pi / 2) @ np.array([0.0, 0.0, 1.0]),
        [1.0, 0.0, 0.0],
        atol=1e-15,
    )
