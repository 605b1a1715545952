"""Rotation and direction angles (pure numpy, batched over leading axes)."""

from __future__ import annotations

import numpy as np


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of rotation matrices ``R`` [..., 3, 3], in [0, pi].

    Uses ``atan2(|vee(R - R^T)| / 2, (trace(R) - 1) / 2)``, which stays accurate near 0 and pi
    (``arccos`` of the trace loses half the digits near 0).
    """
    R = np.asarray(R, np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def relative_rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle in radians of ``R_a^T R_b``: the geodesic distance between rotations [..., 3, 3]."""
    R_a = np.asarray(R_a, np.float64)
    R_b = np.asarray(R_b, np.float64)
    return rotation_angle(np.swapaxes(R_a, -1, -2) @ R_b)


def angle_between_vectors(a: np.ndarray, b: np.ndarray, *, undirected: bool = False) -> np.ndarray:
    """Angle in radians between vectors ``a`` and ``b`` [..., D], in [0, pi].

    Computed as ``atan2(|a x b|, a . b)`` (for D = 3; for other D through the Gram
    determinant), stable at small angles. A zero vector makes the angle pi / 2 (no direction
    agrees with it). With ``undirected`` the sign of the vectors is ignored:
    ``min(angle, pi - angle)``, in [0, pi / 2].
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    dot = np.sum(a * b, axis=-1)
    if a.shape[-1] == 3:
        cross = np.linalg.norm(np.cross(a, b), axis=-1)
    else:
        na2 = np.sum(a * a, axis=-1)
        nb2 = np.sum(b * b, axis=-1)
        cross = np.sqrt(np.maximum(na2 * nb2 - dot * dot, 0.0))
    angle = np.arctan2(cross, dot)
    zero = (np.linalg.norm(a, axis=-1) == 0.0) | (np.linalg.norm(b, axis=-1) == 0.0)
    angle = np.where(zero, np.pi / 2.0, angle)
    if undirected:
        angle = np.minimum(angle, np.pi - angle)
    return angle


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``M`` [..., 3, 3] in Frobenius norm (SVD, det = +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros((*U.shape[:-2], 3))
    D[..., 0] = 1.0
    D[..., 1] = 1.0
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def rotation_about_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """[3, 3] rotation by ``angle`` radians about ``axis`` [3] (right-hand rule, Rodrigues)."""
    k = np.asarray(axis, np.float64)
    k = k / np.linalg.norm(k)
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * Kx + (1.0 - np.cos(angle)) * (Kx @ Kx)
