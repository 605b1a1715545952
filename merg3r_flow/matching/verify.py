"""Geometric verification of matches with the aligned cameras (MERG3R Sec. 3.4).

A match (x0 in image 0, x1 in image 1), both in original-image pixels (OpenCV centres), is lifted
to 3D with the z-depth of its image and reprojected into the other image with the aligned world
cameras; it is kept when the reprojection error is under ``threshold_px`` (paper: 8 px):

- both depths valid: the bidirectional error ``max(|pi_1(X_0) - x1|, |pi_0(X_1) - x0|)``;
- one depth valid: that direction's error;
- no depth: the epipolar (Sampson) distance of the aligned cameras' fundamental matrix, in
  pixels (``sqrt`` of the Sampson error), with the same threshold.

A pair where one image has no aligned camera yet (``align`` left it out; ``track`` registers it
against the tracks) is verified by :func:`verify_fundamental`: a fundamental matrix fitted to the
matches by RANSAC, matches within ``threshold_px`` of their epipolar lines kept, none when fewer
than ``min_inliers`` agree.

Depth maps are at the prediction resolution of their subset, looked up through
``pred_from_orig``; they are in subset units and are multiplied by ``depth_scale`` (the subset's
Sim(3) scale ``s``) to world units. A lifted point behind the other camera fails.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

#: per-match verification method codes in :attr:`Verification.method`.
METHOD_EPIPOLAR = 0
METHOD_ONE_WAY = 1
METHOD_BIDIRECTIONAL = 2
#: a pair with an image that has no aligned camera: a fundamental matrix fitted by RANSAC
METHOD_FUNDAMENTAL = 3


class VerifyOptions(BaseModel):
    """Options of geometric verification.

    Attributes:
        threshold_px: largest reprojection (or epipolar) error kept, original-image pixels.
        interpolation: depth lookup: nearest pixel or bilinear (bilinear needs all four
            neighbours valid, else falls back to the nearest).
        epipolar_fallback: verify depth-less matches with the Sampson distance; when False
            they are rejected.
    """

    model_config = ConfigDict(extra="forbid")

    threshold_px: float = Field(default=8.0, gt=0.0)
    interpolation: Literal["nearest", "bilinear"] = "bilinear"
    epipolar_fallback: bool = True


@dataclass(frozen=True)
class DepthView:
    """The depth of one image for verification and lifting.

    Attributes:
        depth: [h, w] float32 z-depth at the prediction resolution, subset units; 0 = none.
        pred_from_orig: [2, 3] affine from original to prediction pixels (OpenCV centres).
        depth_scale: multiplier to world units (the subset's Sim(3) scale ``s``).
        confidence: optional [h, w] float32 confidence (0 = none), same grid as ``depth``.
    """

    depth: np.ndarray
    pred_from_orig: np.ndarray
    depth_scale: float = 1.0
    confidence: np.ndarray | None = None


@dataclass(frozen=True)
class Verification:
    """The outcome of verifying one pair's matches.

    Attributes:
        mask: [M] bool, True for verified matches.
        error: [M] float64 error used for the decision (pixels; inf when not computable).
        method: [M] int8 METHOD_* code per match.
        raw: number of matches given.
        verified: number kept.
    """

    mask: np.ndarray
    error: np.ndarray
    method: np.ndarray
    raw: int
    verified: int


def sample_grid(
    grid: np.ndarray,
    pred_from_orig: np.ndarray,
    xy: np.ndarray,
    interpolation: Literal["nearest", "bilinear"] = "bilinear",
) -> np.ndarray:
    """Values of a prediction-resolution map at original-image points.

    Args:
        grid: [h, w] map (0 = invalid).
        pred_from_orig: [2, 3] affine original -> prediction pixels.
        xy: [M, 2] points in original pixels (OpenCV centres).
        interpolation: nearest, or bilinear over four valid neighbours (nearest otherwise).

    Returns:
        [M] float64 values; 0 where the point falls outside the map or on invalid pixels.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    h, w = grid.shape
    p = xy @ np.asarray(pred_from_orig, np.float64)[:, :2].T + np.asarray(pred_from_orig)[:, 2]
    u, v = p[:, 0], p[:, 1]
    out = np.zeros(len(xy))
    inside = (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    ui = np.clip(np.rint(u), 0, w - 1).astype(np.int64)
    vi = np.clip(np.rint(v), 0, h - 1).astype(np.int64)
    out[inside] = grid[vi[inside], ui[inside]]
    if interpolation == "bilinear":
        u0 = np.floor(u).astype(np.int64)
        v0 = np.floor(v).astype(np.int64)
        ok = inside & (u0 >= 0) & (v0 >= 0) & (u0 + 1 < w) & (v0 + 1 < h)
        if ok.any():
            a, b = u0[ok], v0[ok]
            fu, fv = u[ok] - a, v[ok] - b
            q = np.stack([grid[b, a], grid[b, a + 1], grid[b + 1, a], grid[b + 1, a + 1]])
            good = np.all(q > 0, axis=0)
            val = (
                q[0] * (1 - fu) * (1 - fv)
                + q[1] * fu * (1 - fv)
                + q[2] * (1 - fu) * fv
                + q[3] * fu * fv
            )
            idx = np.nonzero(ok)[0]
            out[idx[good]] = val[good]
    return out


def sample_depth(
    view: DepthView,
    xy: np.ndarray,
    interpolation: Literal["nearest", "bilinear"] = "bilinear",
) -> np.ndarray:
    """[M] world-unit z-depth (``depth * depth_scale``) at original-image points; 0 = none."""
    return sample_grid(view.depth, view.pred_from_orig, xy, interpolation) * float(view.depth_scale)


def lift(xy: np.ndarray, z: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray) -> np.ndarray:
    """World points of pixels with z-depth.

    Args:
        xy: [M, 2] pixels (OpenCV centres) of an image with intrinsics ``K`` [3, 3].
        z: [M] z-depth in world units.
        cam_from_world: [3, 4] world-to-camera.

    Returns:
        [M, 3] world points ``R^T (z K^-1 [x, y, 1] - t)``.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    h = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    x_cam = (h @ np.linalg.inv(K).T) * np.asarray(z, np.float64)[:, None]
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    return (x_cam - t) @ R


def project(
    x_world: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [M, 2] and z-depths [M] of world points [M, 3] in a camera (OpenCV)."""
    x_cam = x_world @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    z = x_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (x_cam @ np.asarray(K, np.float64).T)[:, :2] / z[:, None]
    return uv, z


def fundamental_matrix(
    cam0: np.ndarray, K0: np.ndarray, cam1: np.ndarray, K1: np.ndarray
) -> np.ndarray:
    """[3, 3] F with ``x1^T F x0 = 0`` for two world-to-camera [3, 4] cameras."""
    R = cam1[:, :3] @ cam0[:, :3].T
    t = cam1[:, 3] - R @ cam0[:, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(K1).T @ tx @ R @ np.linalg.inv(K0)


def sampson_distance(xy0: np.ndarray, xy1: np.ndarray, F: np.ndarray) -> np.ndarray:
    """[M] first-order geometric (Sampson) distance in pixels of matches under ``F``."""
    h0 = np.concatenate([np.asarray(xy0, np.float64), np.ones((len(xy0), 1))], axis=1)
    h1 = np.concatenate([np.asarray(xy1, np.float64), np.ones((len(xy1), 1))], axis=1)
    Fx0 = h0 @ F.T
    Ftx1 = h1 @ F
    num = np.sum(h1 * Fx0, axis=1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(np.where(den > 0, num / den, np.inf))


def _reproj_error(
    xy_src: np.ndarray,
    z_src: np.ndarray,
    cam_src: np.ndarray,
    K_src: np.ndarray,
    xy_dst: np.ndarray,
    cam_dst: np.ndarray,
    K_dst: np.ndarray,
) -> np.ndarray:
    X = lift(xy_src, z_src, cam_src, K_src)
    uv, z = project(X, cam_dst, K_dst)
    err = np.linalg.norm(uv - xy_dst, axis=1)
    return np.where((z > 0) & np.isfinite(err), err, np.inf)


def verify_matches(
    xy0: np.ndarray,
    xy1: np.ndarray,
    cam0: np.ndarray,
    K0: np.ndarray,
    cam1: np.ndarray,
    K1: np.ndarray,
    z0: np.ndarray | None = None,
    z1: np.ndarray | None = None,
    options: VerifyOptions | None = None,
) -> Verification:
    """Verify one pair's matches (see the module docstring).

    Args:
        xy0, xy1: [M, 2] matched keypoints in original pixels (OpenCV centres) of images 0, 1.
        cam0, cam1: [3, 4] aligned world-to-camera transforms (world frame, world units).
        K0, K1: [3, 3] intrinsics at original resolution.
        z0, z1: [M] world-unit z-depths at the keypoints (0 = none; see :func:`sample_depth`),
            or None when the image has no depth at all.
        options: threshold and fallback.

    Returns:
        the per-match mask, error and method, and the raw/verified counts.
    """
    o = options or VerifyOptions()
    xy0 = np.asarray(xy0, np.float64).reshape(-1, 2)
    xy1 = np.asarray(xy1, np.float64).reshape(-1, 2)
    m = len(xy0)
    z0 = np.zeros(m) if z0 is None else np.asarray(z0, np.float64)
    z1 = np.zeros(m) if z1 is None else np.asarray(z1, np.float64)
    v0, v1 = z0 > 0, z1 > 0
    err = np.full(m, np.inf)
    method = np.full(m, METHOD_EPIPOLAR, np.int8)
    e01 = np.full(m, np.inf)
    e10 = np.full(m, np.inf)
    if v0.any():
        e01[v0] = _reproj_error(xy0[v0], z0[v0], cam0, K0, xy1[v0], cam1, K1)
    if v1.any():
        e10[v1] = _reproj_error(xy1[v1], z1[v1], cam1, K1, xy0[v1], cam0, K0)
    both = v0 & v1
    err[both] = np.maximum(e01[both], e10[both])
    method[both] = METHOD_BIDIRECTIONAL
    only0, only1 = v0 & ~v1, v1 & ~v0
    err[only0] = e01[only0]
    err[only1] = e10[only1]
    method[only0 | only1] = METHOD_ONE_WAY
    none = ~(v0 | v1)
    if none.any() and o.epipolar_fallback:
        F = fundamental_matrix(np.asarray(cam0, np.float64), K0, np.asarray(cam1, np.float64), K1)
        err[none] = sampson_distance(xy0[none], xy1[none], F)
    mask = err < o.threshold_px
    return Verification(mask, err, method, m, int(mask.sum()))


def verify_with_depth_views(
    xy0: np.ndarray,
    xy1: np.ndarray,
    cam0: np.ndarray,
    K0: np.ndarray,
    cam1: np.ndarray,
    K1: np.ndarray,
    view0: DepthView | None,
    view1: DepthView | None,
    options: VerifyOptions | None = None,
) -> Verification:
    """:func:`verify_matches` with depths looked up in each image's :class:`DepthView`
    (None: that image has no depth, e.g. a sparse-depth backend)."""
    o = options or VerifyOptions()
    z0 = None if view0 is None else sample_depth(view0, xy0, o.interpolation)
    z1 = None if view1 is None else sample_depth(view1, xy1, o.interpolation)
    return verify_matches(xy0, xy1, cam0, K0, cam1, K1, z0, z1, o)


def verify_fundamental(
    xy0: np.ndarray, xy1: np.ndarray, threshold_px: float, min_inliers: int = 15, seed: int = 0
) -> Verification:
    """Verify one pair's matches without cameras: RANSAC fundamental matrix (OpenCV MAGSAC++,
    plain RANSAC where MAGSAC++ fails on a degenerate sample).

    Args:
        xy0, xy1: [M, 2] matched keypoints in original pixels of images 0 and 1.
        threshold_px: RANSAC inlier threshold, the epipolar distance in pixels.
        min_inliers: fewest inliers for the pair to count; below it nothing is kept.
        seed: OpenCV's RNG seed (the fit is deterministic for a given seed).

    Returns:
        mask (RANSAC inliers), error (Sampson distance to the fitted F, inf where none), method
        ``METHOD_FUNDAMENTAL``.
    """
    import cv2

    xy0 = np.asarray(xy0, np.float64).reshape(-1, 2)
    xy1 = np.asarray(xy1, np.float64).reshape(-1, 2)
    m = len(xy0)
    method = np.full(m, METHOD_FUNDAMENTAL, np.int8)
    err = np.full(m, np.inf)
    mask = np.zeros(m, bool)
    if m >= max(8, min_inliers):
        F, inl = None, None
        # MAGSAC++ first; OpenCV's USAC can assert on degenerate samples, then plain RANSAC
        for flag in (cv2.USAC_MAGSAC, cv2.FM_RANSAC):
            cv2.setRNGSeed(int(seed))
            try:
                F, inl = cv2.findFundamentalMat(xy0, xy1, flag, float(threshold_px), 0.9999, 10000)
                break
            except cv2.error:
                continue
        if F is not None and F.shape == (3, 3) and inl is not None:
            err = sampson_distance(xy0, xy1, F)
            mask = inl.reshape(-1).astype(bool) & (err < threshold_px)
            if mask.sum() < min_inliers:
                mask[:] = False
    return Verification(mask, err, method, m, int(mask.sum()))
