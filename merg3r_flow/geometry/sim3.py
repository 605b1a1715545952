"""Similarity transforms Sim(3): ``y = s R x + t`` with scale ``s > 0``, rotation ``R`` [3, 3]
and translation ``t`` [3]; represented as the tuple ``(s, R, t)``.

Includes the (weighted) Umeyama least-squares fit, used by evaluation (aligning predicted camera
centres to a reference) and by the align stage (merging sub-reconstructions).
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.geometry.cameras import CameraSet

Sim3 = tuple[float, np.ndarray, np.ndarray]


def umeyama(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    with_scale: bool = True,
) -> Sim3:
    """Least-squares similarity (or rigid) transform mapping ``src`` onto ``dst``.

    Minimises ``sum_i w_i |dst_i - (s R src_i + t)|^2`` in closed form (Umeyama 1991, with
    per-point weights: weighted means, weighted cross-covariance and weighted source variance).

    Args:
        src: [N, 3] source points.
        dst: [N, 3] target points (same units as the result's ``t``).
        weights: optional [N] non-negative weights (uniform when ``None``); they need not sum
            to 1.
        with_scale: fit the scale; when False ``s = 1`` (a rigid SE(3) fit).

    Returns:
        ``(s, R, t)`` with ``dst ≈ s R src + t``; ``R`` is a proper rotation (det +1).

    Raises:
        ValueError: shapes disagree, fewer than 2 points carry weight, weights are negative
            or not finite, or the weighted source points all coincide.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"umeyama: src and dst must both be [N, 3], got {src.shape}, {dst.shape}")
    n = src.shape[0]
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape != (n,):
        raise ValueError(f"umeyama: weights must be [{n}], got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("umeyama: weights must be finite and non-negative")
    if np.count_nonzero(w) < 2:
        raise ValueError("umeyama: need at least 2 points with positive weight")
    w = w / w.sum()
    mu_src = w @ src
    mu_dst = w @ dst
    xs = src - mu_src
    xd = dst - mu_dst
    cov = (xd * w[:, None]).T @ xs  # [3, 3] = sum_i w_i xd_i xs_i^T
    var_src = float(w @ np.sum(xs * xs, axis=1))
    if var_src <= 1e-300:
        raise ValueError("umeyama: the weighted source points all coincide")
    U, S, Vt = np.linalg.svd(cov)
    D = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2] = -1.0
    R = (U * D) @ Vt
    s = float(np.sum(S * D) / var_src) if with_scale else 1.0
    t = mu_dst - s * R @ mu_src
    return s, R, t


def identity_sim3() -> Sim3:
    """The identity ``(1, I, 0)``."""
    return 1.0, np.eye(3), np.zeros(3)


def apply_sim3(sim: Sim3, x: np.ndarray) -> np.ndarray:
    """``s R x + t`` for points ``x`` [..., 3]."""
    s, R, t = sim
    return s * np.asarray(x, np.float64) @ np.asarray(R).T + np.asarray(t)


def compose_sim3(a: Sim3, b: Sim3) -> Sim3:
    """``a ∘ b``: first ``b``, then ``a``; ``apply(compose(a, b), x) = apply(a, apply(b, x))``."""
    sa, Ra, ta = a
    sb, Rb, tb = b
    return sa * sb, Ra @ Rb, sa * Ra @ tb + ta


def invert_sim3(sim: Sim3) -> Sim3:
    """The inverse ``(1/s, R^T, -R^T t / s)``."""
    s, R, t = sim
    Rt = np.asarray(R).T
    return 1.0 / s, Rt, -(Rt @ np.asarray(t)) / s


def sim3_to_matrix(sim: Sim3) -> np.ndarray:
    """[4, 4] homogeneous matrix ``[[s R, t], [0, 1]]``."""
    s, R, t = sim
    M = np.eye(4)
    M[:3, :3] = s * np.asarray(R)
    M[:3, 3] = t
    return M


def sim3_from_matrix(M: np.ndarray) -> Sim3:
    """Inverse of :func:`sim3_to_matrix` for a [4, 4] (or [3, 4]) matrix with positive scale."""
    M = np.asarray(M, np.float64)
    A = M[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    if s <= 0:
        raise ValueError("sim3_from_matrix: the linear part has non-positive determinant")
    return s, A / s, M[:3, 3].copy()


def transform_poses(cam_from_world: np.ndarray, sim: Sim3) -> np.ndarray:
    """Express cameras in the world ``new = s R old + t`` (scaling camera units by ``s``).

    Args:
        cam_from_world: [N, 3, 4] poses ``[R_c | t_c]`` in the old world.
        sim: ``(s, R, t)`` mapping old world points to new ones.

    Returns:
        [N, 3, 4] poses ``[R_c R^T | s t_c - R_c R^T t]``: camera centres map by ``sim``, and a
        point's z-depth is multiplied by ``s``.
    """
    s, R, t = sim
    P = np.asarray(cam_from_world, np.float64)
    Rc = P[..., :3] @ np.asarray(R).T
    tc = s * P[..., 3] - np.einsum("...ij,j->...i", Rc, np.asarray(t))
    return np.concatenate([Rc, tc[..., None]], axis=-1)


def transform_camera_set(cameras: CameraSet, sim: Sim3) -> CameraSet:
    """``cameras`` with poses moved by :func:`transform_poses`; intrinsics unchanged."""
    return CameraSet(
        names=cameras.names,
        cam_from_world=transform_poses(cameras.cam_from_world, sim),
        K=cameras.K,
        width=cameras.width,
        height=cameras.height,
        distortion=cameras.distortion,
    )
