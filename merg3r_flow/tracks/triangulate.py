"""Multi-view DLT triangulation of many tracks at once, with cheirality and angle checks.

Every observation contributes two rows ``x_n P_3 - P_1``, ``y_n P_3 - P_2`` (normalised image
coordinates ``K^-1 x``, ``P = cam_from_world``, rows scaled to unit norm); each track's 4x4
normal matrix ``A^T A`` is accumulated with ``add.at`` and its smallest eigenvector is the
homogeneous point. A track is accepted when the point lies in front of every observing camera,
its triangulation angle (largest angle between the first observation's ray and another
observation's ray, a lower bound within a factor 2 of the largest pairwise angle) reaches
``min_angle_deg`` and its mean reprojection error is below ``max_error_px``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class TriangulationOptions(BaseModel):
    """Acceptance and confidence of DLT triangulation.

    Attributes:
        min_angle_deg: smallest triangulation angle accepted (degrees).
        max_error_px: largest mean reprojection error accepted (original pixels).
        confidence_angle_deg: angle at which the angle factor of the confidence saturates.
        confidence_error_px: error scale of the confidence: ``1 / (1 + (e / scale)^2)``.
    """

    model_config = ConfigDict(extra="forbid")

    min_angle_deg: float = Field(default=1.5, ge=0.0)
    max_error_px: float = Field(default=8.0, gt=0.0)
    confidence_angle_deg: float = Field(default=5.0, gt=0.0)
    confidence_error_px: float = Field(default=2.0, gt=0.0)


@dataclass(frozen=True)
class Triangulation:
    """DLT result per track.

    Attributes:
        xyz: [L, 3] float64 world points (NaN where the solve degenerated).
        valid: [L] bool all checks passed.
        in_front: [L] bool the point is in front of every observing camera (cheirality).
        angle_deg: [L] triangulation angle (degrees).
        error_px: [L] mean reprojection error (pixels).
        confidence: [L] float32 in [0, 1]: ``min(1, angle / confidence_angle) /
            (1 + (error / confidence_error)^2)``, 0 for invalid tracks.
    """

    xyz: np.ndarray
    valid: np.ndarray
    in_front: np.ndarray
    angle_deg: np.ndarray
    error_px: np.ndarray
    confidence: np.ndarray


def triangulate_tracks(
    track: np.ndarray,
    xy: np.ndarray,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    num_tracks: int | None = None,
    options: TriangulationOptions | None = None,
) -> Triangulation:
    """Triangulate every track from its observations.

    Args:
        track: [O] int track id of every observation (0..L-1).
        xy: [O, 2] observed pixels (original resolution, OpenCV centres).
        cam_from_world: [O, 3, 4] the observing camera of every observation (world frame).
        K: [O, 3, 3] its intrinsics at original resolution.
        num_tracks: L (default ``track.max() + 1``).
        options: acceptance thresholds and the confidence model.

    Returns:
        per-track points and checks (tracks with fewer than 2 observations are invalid).
    """
    o = options or TriangulationOptions()
    track = np.asarray(track, np.int64)
    n_obs = track.size
    L = int(track.max()) + 1 if num_tracks is None and n_obs else int(num_tracks or 0)
    P = np.asarray(cam_from_world, np.float64)
    Kf = np.asarray(K, np.float64)
    xyh = np.concatenate([np.asarray(xy, np.float64), np.ones((n_obs, 1))], axis=1)
    xn = np.einsum("oij,oj->oi", np.linalg.inv(Kf), xyh)
    xn = xn[:, :2] / xn[:, 2:3]
    r1 = xn[:, 0:1] * P[:, 2] - P[:, 0]
    r2 = xn[:, 1:2] * P[:, 2] - P[:, 1]
    r1 /= np.maximum(np.linalg.norm(r1, axis=1, keepdims=True), 1e-12)
    r2 /= np.maximum(np.linalg.norm(r2, axis=1, keepdims=True), 1e-12)
    ata = np.einsum("oi,oj->oij", r1, r1) + np.einsum("oi,oj->oij", r2, r2)
    normal = np.zeros((L, 4, 4))
    np.add.at(normal, track, ata)
    count = np.bincount(track, minlength=L)
    _, vecs = np.linalg.eigh(normal)
    Xh = vecs[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = Xh[:, :3] / Xh[:, 3:4]
    finite = np.all(np.isfinite(xyz), axis=1) & (np.abs(Xh[:, 3]) > 1e-12) & (count >= 2)
    xyz[~finite] = np.nan

    Xo = xyz[track]
    x_cam = np.einsum("oij,oj->oi", P[:, :, :3], Xo) + P[:, :, 3]
    z = x_cam[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        uv = np.einsum("oij,oj->oi", Kf, x_cam)
        uv = uv[:, :2] / uv[:, 2:3]
    err = np.linalg.norm(uv - xyh[:, :2], axis=1)
    behind = np.zeros(L, np.int64)
    np.add.at(behind, track, ~(z > 0))
    in_front = finite & (behind == 0)
    err_sum = np.bincount(track, weights=np.where(np.isfinite(err), err, 1e9), minlength=L)
    error_px = np.where(count > 0, err_sum / np.maximum(count, 1), np.inf)

    centres = -np.einsum("oji,oj->oi", P[:, :, :3], P[:, :, 3])
    ray = Xo - centres
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-300)
    first = np.full(L, -1, np.int64)
    order = np.argsort(track, kind="stable")
    starts = np.searchsorted(track[order], np.arange(L))
    clipped = np.minimum(starts, max(n_obs - 1, 0))
    has = (starts < n_obs) & (track[order][clipped] == np.arange(L)) if n_obs else starts < 0
    first[has] = order[clipped[has]]
    cosang = np.einsum("oi,oi->o", ray, ray[first[track]]) if n_obs else np.zeros(0)
    ang = np.degrees(np.arccos(np.clip(np.nan_to_num(cosang, nan=1.0), -1.0, 1.0)))
    angle_deg = np.zeros(L)
    np.maximum.at(angle_deg, track, ang)

    valid = in_front & (angle_deg >= o.min_angle_deg) & (error_px < o.max_error_px)
    conf = np.minimum(1.0, angle_deg / o.confidence_angle_deg) / (
        1.0 + (error_px / o.confidence_error_px) ** 2
    )
    conf = np.where(valid, conf, 0.0).astype(np.float32)
    return Triangulation(xyz, valid, in_front, angle_deg, error_px, conf)
