"""Rotations, their exponential and logarithm, and direction angles (pure numpy, batched over
leading axes).

The one numpy owner of the SO(3) primitives: :func:`skew` (``[w]_x``), :func:`so3_exp`
(axis-angle -> matrix) and :func:`so3_log` (matrix -> axis-angle), the latter two through
scipy's ``Rotation``. The gradient-safe torch version lives in
:mod:`merg3r_flow.geometry.rotations_torch`.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[..., 3, 3] cross-product matrices ``[v]_x`` of vectors ``v`` [..., 3]:
    ``skew(v) @ x == cross(v, x)``."""
    v = np.asarray(v, np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def so3_exp(w: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation matrices ``exp([w]_x)`` of axis-angle vectors ``w`` [..., 3]
    (radians; the rotation is by ``|w|`` about ``w / |w|``, right-hand rule).

    scipy's ``Rotation.from_rotvec`` (through the quaternion; accurate at any angle, including
    0).
    """
    from scipy.spatial.transform import Rotation

    w = np.asarray(w, np.float64)
    if w.shape[-1:] != (3,):
        raise ValueError(f"so3_exp: expected [..., 3] axis-angle vectors, got {w.shape}")
    flat = w.reshape(-1, 3)
    if not flat.shape[0]:
        return np.zeros((*w.shape[:-1], 3, 3))
    return Rotation.from_rotvec(flat).as_matrix().reshape(*w.shape[:-1], 3, 3)


def so3_log(R: np.ndarray) -> np.ndarray:
    """[..., 3] axis-angle vectors (radians, norm in [0, pi]) of rotation matrices ``R``
    [..., 3, 3]: the inverse of :func:`so3_exp`.

    scipy's ``Rotation.from_matrix(R).as_rotvec()`` (a matrix that is not exactly a rotation is
    first replaced by the nearest one).
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"so3_log: expected [..., 3, 3] matrices, got {R.shape}")
    flat = R.reshape(-1, 3, 3)
    if not flat.shape[0]:
        return np.zeros((*R.shape[:-2], 3))
    return Rotation.from_matrix(flat).as_rotvec().reshape(*R.shape[:-2], 3)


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
    """[3, 3] rotation by ``angle`` radians about ``axis`` [3] (right-hand rule):
    :func:`so3_exp` of ``angle * axis / |axis|``."""
    k = np.asarray(axis, np.float64)
    return so3_exp(k / np.linalg.norm(k) * angle)
