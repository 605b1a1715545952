"""The camera model of the bundle adjustment, in numpy (float64 evaluation) and torch (solver).

``pi(X) = (f_x x_d + c_x, f_y y_d + c_y)`` with ``(x, y) = (X_c / Z_c, Y_c / Z_c)``, the camera
point ``X_c = R X + t`` and ``(x_d, y_d) = (x, y) (1 + k1 (x^2 + y^2))`` (SIMPLE_RADIAL; ``k1 =
0`` is PINHOLE). Pixels are OpenCV centres: COLMAP's ``img_from_cam`` gives the same pixels
plus 0.5. The rotations (numpy and torch) live in :mod:`merg3r_flow.geometry.rotations` and
:mod:`merg3r_flow.geometry.rotations_torch`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


def project(
    x_cam: np.ndarray, K: np.ndarray, k1: np.ndarray | float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of camera-frame points.

    Args:
        x_cam: [M, 3] points in camera frames.
        K: [M, 3, 3] or [3, 3] intrinsics (zero skew), OpenCV centres.
        k1: [M] or scalar radial distortion.

    Returns:
        ``(uv, z)``: [M, 2] pixels (inf where ``z <= 0``) and [M] z-depths.
    """
    x_cam = np.asarray(x_cam, np.float64).reshape(-1, 3)
    K = np.broadcast_to(np.asarray(K, np.float64), (len(x_cam), 3, 3))
    z = x_cam[:, 2]
    front = z > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = x_cam[:, :2] / np.where(front, z, 1.0)[:, None]
    d = 1.0 + np.asarray(k1, np.float64) * np.sum(xy * xy, axis=1)
    xy = xy * np.broadcast_to(d, (len(x_cam),))[:, None]
    uv = np.stack([K[:, 0, 0] * xy[:, 0] + K[:, 0, 2], K[:, 1, 1] * xy[:, 1] + K[:, 1, 2]], 1)
    uv[~front] = np.inf
    return uv, z


#: observations whose reprojection errors are computed at once (memory, not speed)
ERROR_BLOCK = 1 << 18


def reprojection_errors(
    cam_from_world: np.ndarray,
    K: np.ndarray,
    k1: np.ndarray,
    points: np.ndarray,
    obs_camera: np.ndarray,
    obs_point: np.ndarray,
    obs_xy: np.ndarray,
) -> np.ndarray:
    """[M] float64 pixel distance of each observation to its point's projection.

    Args:
        cam_from_world: [N, 3, 4]; K: [N, 3, 3]; k1: [N] (original pixels, OpenCV centres).
        points: [P, 3] world points.
        obs_camera: [M] camera rows (-1: no camera); obs_point: [M] point rows.
        obs_xy: [M, 2] observed pixels.

    Returns:
        Errors in pixels; ``inf`` where the point is behind the camera (or on its plane),
        ``nan`` where the observation has no camera.
    """
    m = len(obs_point)
    err = np.full(m, np.nan)
    obs_camera, obs_point = np.asarray(obs_camera), np.asarray(obs_point)
    rows_with_camera = np.flatnonzero(obs_camera >= 0)
    poses = np.asarray(cam_from_world, np.float64)
    K, k1 = np.asarray(K, np.float64), np.asarray(k1, np.float64)
    points, obs_xy = np.asarray(points, np.float64), np.asarray(obs_xy, np.float64)
    # a block of observations at a time: the gathered [B, 3, 4] poses and [B, 3, 3]
    # intrinsics are about 250 bytes per observation (1.3 GB at 5 M), each row's arithmetic
    # the same whatever the block
    for a in range(0, rows_with_camera.size, ERROR_BLOCK):
        rows = rows_with_camera[a : a + ERROR_BLOCK]
        cam = obs_camera[rows]
        P = poses[cam]
        X = points[obs_point[rows]]
        x_cam = np.einsum("mij,mj->mi", P[:, :, :3], X) + P[:, :, 3]
        uv, _z = project(x_cam, K[cam], k1[cam])
        with np.errstate(invalid="ignore"):
            e = np.linalg.norm(uv - obs_xy[rows], axis=1)
        err[rows] = np.where(np.isfinite(e), e, np.inf)
    return err


def error_stats(errors: np.ndarray) -> dict[str, float]:
    """Mean, median and 90th percentile of finite errors (0 when there are none)."""
    e = np.asarray(errors, np.float64)
    e = e[np.isfinite(e)]
    if not e.size:
        return {"mean": 0.0, "median": 0.0, "p90": 0.0}
    return {
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "p90": float(np.quantile(e, 0.9)),
    }


# --------------------------------------------------------------------------- torch


def project_torch(
    x_cam: torch.Tensor,
    fx: torch.Tensor,
    fy: torch.Tensor,
    k1: torch.Tensor | None,
    z_min: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Focal-scaled image coordinates ``(f_x x_d, f_y y_d)`` of camera points [M, 3] (add the
    principal point to get pixels); the depth is clamped to ``z_min`` (camera units)."""
    z = x_cam[:, 2].clamp_min(z_min)
    x = x_cam[:, 0] / z
    y = x_cam[:, 1] / z
    if k1 is not None:
        d = 1.0 + k1 * (x * x + y * y)
        x, y = x * d, y * d
    return fx * x, fy * y
