"""Pure numpy conversions from the native outputs of neural geometry models to the backend
contract of :mod:`merg3r_flow.backends.base`.

Conventions (as in the contract): cameras are ``cam_from_world`` [..., 3, 4], OpenCV axes
(x right, y down, z forward); pixel coordinates have OpenCV centres (the top-left pixel centre
is (0, 0)); depth is z-depth; ``pred_from_orig`` [2, 3] maps original-image pixels to
prediction pixels. Nothing here imports torch: the adapters (``vggt.py``, ``pi3.py``) move
tensors to numpy and call these functions.

Topics:

- preprocessing geometry: the prediction size and the exact ``pred_from_orig`` of VGGT's
  "crop" and "pad" modes and of Pi3's pixel-limited resize (:func:`vggt_frame_layout`,
  :func:`pi3_target_size`, :func:`pi3_frame_layout`, :func:`batch_layouts`),
  and which prediction pixels show the image (:func:`content_mask`);
- poses: camera-to-world -> ``cam_from_world`` (:func:`cam_from_world_from_cam_to_world`),
  VGGT's ``absT_quaR_FoV`` pose encoding -> extrinsics and intrinsics
  (:func:`vggt_pose_encoding_to_cameras`, with :func:`quat_xyzw_to_matrix`);
- intrinsics from camera-frame point maps by (robust, weighted) least squares
  (:func:`intrinsics_from_local_points`) and depth from their z (:func:`depth_from_local_points`);
- confidence normalisation to the contract's ">= 0, 0 = no estimate"
  (:func:`vggt_confidence`, :func:`pi3_confidence`);
- the final clean-up that enforces the no-estimate and unregistered conventions
  (:func:`finalize_frames`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from merg3r_flow.backends.base import resize_crop_affine

PATCH_SIZE: int = 14
"""Patch size of the ViT encoders of VGGT and Pi3: prediction sides are multiples of it."""

VGGT_IMAGE_SIZE: int = 518
"""VGGT's input width ("crop" mode) or longest side ("pad" mode), in pixels."""

PI3_PIXEL_LIMIT: int = 255_000
"""Pi3's default upper bound on ``width * height`` of its input, in pixels."""


# ---------------------------------------------------------------------------------------------
# Preprocessing geometry
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameLayout:
    """How one original image becomes one prediction frame.

    The original ``orig_size`` = (width, height) image is resized to ``resized_size`` (aspect
    kept up to rounding to the patch grid) and placed on a ``canvas_size`` canvas with its
    top-left resized pixel at canvas position ``offset`` = (ox, oy) (negative: the resized image
    is cropped; positive: the canvas is padded). Sizes are (width, height) in pixels.
    """

    orig_size: tuple[int, int]
    resized_size: tuple[int, int]
    canvas_size: tuple[int, int]
    offset: tuple[int, int]

    @property
    def pred_from_orig(self) -> np.ndarray:
        """[2, 3] affine from original pixels to canvas (prediction) pixels, OpenCV centres."""
        sx = self.resized_size[0] / self.orig_size[0]
        sy = self.resized_size[1] / self.orig_size[1]
        return resize_crop_affine(sx, sy, -float(self.offset[0]), -float(self.offset[1]))

    def with_canvas(self, canvas_size: tuple[int, int]) -> FrameLayout:
        """The same frame centred on a larger canvas (extra padding split floor/ceil as VGGT
        does: the left/top side gets ``(extra) // 2``)."""
        dx = canvas_size[0] - self.canvas_size[0]
        dy = canvas_size[1] - self.canvas_size[1]
        if dx < 0 or dy < 0:
            raise ValueError(f"canvas {canvas_size} is smaller than the frame's {self.canvas_size}")
        return FrameLayout(
            self.orig_size,
            self.resized_size,
            canvas_size,
            (self.offset[0] + dx // 2, self.offset[1] + dy // 2),
        )


def _check_size(width: int, height: int) -> None:
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")


def vggt_frame_layout(
    width: int,
    height: int,
    mode: Literal["crop", "pad"] = "crop",
    image_size: int = VGGT_IMAGE_SIZE,
    patch: int = PATCH_SIZE,
) -> FrameLayout:
    """VGGT's ``load_and_preprocess_images`` geometry for one ``width x height`` image.

    - "crop": the width becomes ``image_size``, the height ``round(height * image_size /
      width / patch) * patch`` (Python rounding); a taller result is centre-cropped to
      ``image_size`` rows (``(h - image_size) // 2`` rows removed from the top).
    - "pad": the longer side becomes ``image_size``, the other is rounded to the patch grid the
      same way, and the frame is padded to an ``image_size`` square (``pad // 2`` on the
      left/top).
    """
    _check_size(width, height)
    if mode == "crop":
        new_w = image_size
        new_h = max(patch, round(height * (new_w / width) / patch) * patch)
        canvas = (new_w, min(new_h, image_size))
        offset = (0, -((new_h - image_size) // 2) if new_h > image_size else 0)
    elif mode == "pad":
        if width >= height:
            new_w = image_size
            new_h = max(patch, round(height * (new_w / width) / patch) * patch)
        else:
            new_h = image_size
            new_w = max(patch, round(width * (new_h / height) / patch) * patch)
        canvas = (image_size, image_size)
        offset = ((image_size - new_w) // 2, (image_size - new_h) // 2)
    else:
        raise ValueError(f"mode must be 'crop' or 'pad', got {mode!r}")
    return FrameLayout((width, height), (new_w, new_h), canvas, offset)


def pi3_target_size(
    width: int, height: int, pixel_limit: int = PI3_PIXEL_LIMIT, patch: int = PATCH_SIZE
) -> tuple[int, int]:
    """Pi3's input size (width, height) for a ``width x height`` image: the aspect-preserving
    scale to ``pixel_limit`` pixels, each side rounded to the patch grid, then the side that
    overshoots the aspect is reduced by one patch until ``w * h <= pixel_limit``."""
    _check_size(width, height)
    scale = np.sqrt(pixel_limit / (width * height))
    w_t, h_t = width * scale, height * scale
    k, m = round(w_t / patch), round(h_t / patch)
    while (k * patch) * (m * patch) > pixel_limit:
        if m > 0 and k / m > w_t / h_t:
            k -= 1
        else:
            m -= 1
    return max(1, k) * patch, max(1, m) * patch


def pi3_frame_layout(width: int, height: int, target_size: tuple[int, int]) -> FrameLayout:
    """Pi3 resizes every image of a batch to one ``target_size`` (w, h) with no crop or pad
    (the aspect ratio of images unlike the first changes)."""
    _check_size(width, height)
    return FrameLayout((width, height), target_size, target_size, (0, 0))


def batch_layouts(layouts: list[FrameLayout]) -> list[FrameLayout]:
    """Put frames of unequal canvas sizes on the largest one, centred (VGGT's batching)."""
    if not layouts:
        return []
    size = (max(la.canvas_size[0] for la in layouts), max(la.canvas_size[1] for la in layouts))
    return [la.with_canvas(size) for la in layouts]


def content_mask(
    pred_hw: tuple[int, int], pred_from_orig: np.ndarray, orig_size: tuple[int, int]
) -> np.ndarray:
    """[h, w] bool: prediction pixels whose centre maps inside the original image (False on
    padding). ``orig_size`` is (width, height); ``pred_from_orig`` [2, 3] is axis-aligned."""
    h, w = pred_hw
    a = np.asarray(pred_from_orig, np.float64)
    xo = (np.arange(w) - a[0, 2]) / a[0, 0]
    yo = (np.arange(h) - a[1, 2]) / a[1, 1]
    inside_x = (xo > -0.5) & (xo < orig_size[0] - 0.5)
    inside_y = (yo > -0.5) & (yo < orig_size[1] - 0.5)
    return inside_y[:, None] & inside_x[None, :]


# ---------------------------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------------------------


def cam_from_world_from_cam_to_world(cam_to_world: np.ndarray) -> np.ndarray:
    """[..., 3, 4] ``cam_from_world`` from camera-to-world ``world_from_cam`` [..., 3|4, 4]
    (rigid: ``R^T``, ``-R^T t``)."""
    m = np.asarray(cam_to_world, np.float64)
    R = m[..., :3, :3]
    t = m[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return np.concatenate([Rt, -(Rt @ t[..., None])], axis=-1)


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation of quaternions [..., 4] in (x, y, z, w) order (scalar last, VGGT's
    and SciPy's order). Non-unit quaternions are normalised (``2 / |q|^2`` scaling)."""
    q = np.asarray(q, np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = 2.0 / np.sum(q * q, axis=-1)
    rows = [
        [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
        [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
        [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def vggt_pose_encoding_to_cameras(
    pose_enc: np.ndarray,
    image_hw: tuple[int, int],
    principal_point: Literal["vggt", "centre"] = "vggt",
) -> tuple[np.ndarray, np.ndarray]:
    """Decode VGGT's ``absT_quaR_FoV`` pose encoding [..., 9] = (t [3], quaternion xyzw [4],
    fov_h, fov_w) of an ``image_hw`` = (H, W) prediction.

    Returns:
        cam_from_world [..., 3, 4] (``[R(q) | t]``, OpenCV) and K [..., 3, 3] in prediction
        pixels: ``fy = (H / 2) / tan(fov_h / 2)``, ``fx = (W / 2) / tan(fov_w / 2)``; the
        principal point is VGGT's ``(W / 2, H / 2)`` (``"vggt"``, what its own unprojection of
        pixel indices uses) or the OpenCV image centre ``((W - 1) / 2, (H - 1) / 2)``
        (``"centre"``).
    """
    e = np.asarray(pose_enc, np.float64)
    if e.shape[-1] != 9:
        raise ValueError(f"VGGT pose encoding must have 9 values, got shape {e.shape}")
    H, W = image_hw
    R = quat_xyzw_to_matrix(e[..., 3:7])
    cam_from_world = np.concatenate([R, e[..., :3, None]], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        fy = (H / 2.0) / np.tan(e[..., 7] / 2.0)
        fx = (W / 2.0) / np.tan(e[..., 8] / 2.0)
    if principal_point == "vggt":
        cx, cy = W / 2.0, H / 2.0
    elif principal_point == "centre":
        cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    else:
        raise ValueError(f"principal_point must be 'vggt' or 'centre', got {principal_point!r}")
    K = np.zeros((*e.shape[:-1], 3, 3))
    K[..., 0, 0] = fx
    K[..., 1, 1] = fy
    K[..., 0, 2] = cx
    K[..., 1, 2] = cy
    K[..., 2, 2] = 1.0
    return cam_from_world, K


# ---------------------------------------------------------------------------------------------
# Intrinsics and depth from camera-frame point maps
# ---------------------------------------------------------------------------------------------


def depth_from_local_points(local_points: np.ndarray) -> np.ndarray:
    """[..., h, w] float32 z-depth of camera-frame points [..., h, w, 3] (their z)."""
    return np.asarray(local_points)[..., 2].astype(np.float32)


def _initial_inliers(
    a: np.ndarray,
    b: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    c0x: float,
    c0y: float,
    shared_focal: bool,
    outlier_sigmas: float,
) -> np.ndarray:
    """[2n] bool: equations (u rows, then v rows) consistent with a median focal estimate
    about the image centre; points far off (e.g. a tiny Z) would dominate a least squares."""
    rx = (u - c0x) / np.where(np.abs(a) > 1e-12, a, np.nan)
    ry = (v - c0y) / np.where(np.abs(b) > 1e-12, b, np.nan)
    sel_x = (np.abs(u - c0x) > 1.0) & np.isfinite(rx)
    sel_y = (np.abs(v - c0y) > 1.0) & np.isfinite(ry)
    if not sel_x.any() or not sel_y.any():
        return np.ones(2 * a.size, bool)
    if shared_focal:
        fx0 = fy0 = float(np.median(np.concatenate([rx[sel_x], ry[sel_y]])))
    else:
        fx0, fy0 = float(np.median(rx[sel_x])), float(np.median(ry[sel_y]))
    r = np.concatenate([np.abs(fx0 * a + c0x - u), np.abs(fy0 * b + c0y - v)])
    sigma = 1.4826 * float(np.median(r))
    return r <= max(outlier_sigmas * sigma, 1.0)


def _fit_frame(
    pts: np.ndarray,
    weights: np.ndarray | None,
    estimate_principal_point: bool,
    shared_focal: bool,
    outlier_sigmas: float,
    robust_iterations: int,
    min_points: int,
) -> np.ndarray:
    """K [3, 3] of one frame (see :func:`intrinsics_from_local_points`), NaN when unsolvable."""
    h, w = pts.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    X, Y, Z = (pts[..., i].astype(np.float64) for i in range(3))
    wt = np.ones((h, w)) if weights is None else np.asarray(weights, np.float64)
    ok = np.isfinite(X) & np.isfinite(Y) & np.isfinite(Z) & (Z > 1e-12) & np.isfinite(wt)
    ok &= wt > 0
    if int(ok.sum()) < min_points:
        return np.full((3, 3), np.nan)
    a = X[ok] / Z[ok]
    b = Y[ok] / Z[ok]
    uu, vv, ww = u[ok], v[ok], wt[ok]
    n = a.size
    zeros, ones = np.zeros(n), np.ones(n)
    c0x, c0y = (w - 1) / 2.0, (h - 1) / 2.0
    # Rows for u (first n) and v (last n); unknowns depend on the model.
    if shared_focal and estimate_principal_point:
        A = np.block([[a[:, None], ones[:, None], zeros[:, None]],
                      [b[:, None], zeros[:, None], ones[:, None]]])  # fmt: skip
        rhs = np.concatenate([uu, vv])
    elif shared_focal:
        A = np.concatenate([a, b])[:, None]
        rhs = np.concatenate([uu - c0x, vv - c0y])
    elif estimate_principal_point:
        A = np.block([[a[:, None], ones[:, None], zeros[:, None], zeros[:, None]],
                      [zeros[:, None], zeros[:, None], b[:, None], ones[:, None]]])  # fmt: skip
        rhs = np.concatenate([uu, vv])
    else:
        A = np.block([[a[:, None], zeros[:, None]], [zeros[:, None], b[:, None]]])
        rhs = np.concatenate([uu - c0x, vv - c0y])
    sw = np.concatenate([ww, ww])
    keep = np.ones(2 * n, bool)
    if robust_iterations > 0:
        keep = _initial_inliers(a, b, uu, vv, c0x, c0y, shared_focal, outlier_sigmas)
    x = np.full(A.shape[1], np.nan)
    for it in range(robust_iterations + 1):
        use = keep & (sw > 0)
        if int(use.sum()) < min_points:
            return np.full((3, 3), np.nan)
        sq = np.sqrt(sw[use])[:, None]
        x, *_ = np.linalg.lstsq(A[use] * sq, rhs[use] * sq[:, 0], rcond=None)
        if it == robust_iterations:
            break
        r = np.abs(A @ x - rhs)
        # Robust scale from the residuals of the current inliers (MAD, 1.4826 for Gaussian).
        sigma = 1.4826 * float(np.median(r[use]))
        keep = r <= max(outlier_sigmas * sigma, 1e-6)
    if shared_focal and estimate_principal_point:
        fx = fy = x[0]
        cx, cy = x[1], x[2]
    elif shared_focal:
        fx = fy = x[0]
        cx, cy = c0x, c0y
    elif estimate_principal_point:
        fx, cx, fy, cy = x
    else:
        fx, fy = x
        cx, cy = c0x, c0y
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def intrinsics_from_local_points(
    local_points: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    estimate_principal_point: bool = False,
    shared_focal: bool = False,
    outlier_sigmas: float = 3.0,
    robust_iterations: int = 2,
    min_points: int = 16,
) -> np.ndarray:
    """Pinhole intrinsics [T, 3, 3] that best project camera-frame points onto their pixels.

    Each pixel (u, v) (OpenCV centres: column and row index) of frame t holds a point
    (X, Y, Z) in that camera's frame; the model ``u = fx X / Z + cx``, ``v = fy Y / Z + cy`` is
    linear in (fx, fy, cx, cy) and solved by weighted least squares in pixels. By default the
    principal point is fixed at the image centre ``((w - 1) / 2, (h - 1) / 2)`` (as Pi3 does);
    ``estimate_principal_point`` solves for it too, ``shared_focal`` forces ``fx = fy``.

    Robust to invalid points: non-finite points, ``Z <= 0`` and zero weights are ignored. With
    ``robust_iterations`` > 0, equations far from a median focal estimate about the image centre
    are left out of the first fit, then each of ``robust_iterations`` rounds drops the equations
    whose residual exceeds ``outlier_sigmas`` robust standard deviations (1.4826 * median
    absolute residual of the inliers) and refits. ``robust_iterations=0`` is the plain weighted
    least squares over all valid pixels (Pi3's own recovery).

    Args:
        local_points: [T, h, w, 3] camera-frame points of each prediction pixel.
        weights: [T, h, w] non-negative weights (e.g. confidence), or None for equal weights.
        min_points: fewer usable pixels than this make the frame's K all NaN.

    Returns:
        K [T, 3, 3] float64 in prediction pixels; NaN rows for frames that cannot be solved.
    """
    pts = np.asarray(local_points)
    if pts.ndim != 4 or pts.shape[-1] != 3:
        raise ValueError(f"local_points must be [T, h, w, 3], got shape {pts.shape}")
    if weights is not None and np.shape(weights) != pts.shape[:3]:
        raise ValueError(f"weights must be [T, h, w] = {pts.shape[:3]}, got {np.shape(weights)}")
    return np.stack(
        [
            _fit_frame(
                pts[t],
                None if weights is None else weights[t],
                estimate_principal_point,
                shared_focal,
                outlier_sigmas,
                robust_iterations,
                min_points,
            )
            for t in range(pts.shape[0])
        ]
    ).reshape(pts.shape[0], 3, 3)


# ---------------------------------------------------------------------------------------------
# Confidence
# ---------------------------------------------------------------------------------------------


def vggt_confidence(depth_conf: np.ndarray) -> np.ndarray:
    """Contract confidence of VGGT's ``depth_conf`` (``1 + exp(x) >= 1``): ``depth_conf - 1``
    = ``exp(x)`` > 0, clipped at 0; non-finite values become 0 (no estimate). Monotonic, so the
    ranking of pixels is VGGT's own."""
    c = np.asarray(depth_conf, np.float64) - 1.0
    c = np.where(np.isfinite(c), np.maximum(c, 0.0), 0.0)
    return c.astype(np.float32)


def pi3_confidence(conf_logits: np.ndarray) -> np.ndarray:
    """Contract confidence of Pi3's ``conf`` logits: ``sigmoid(logit)`` in (0, 1) (Pi3's own
    probability that the point is good), computed stably; non-finite logits become 0."""
    x = np.asarray(conf_logits, np.float64)
    finite = np.isfinite(x)
    x = np.where(finite, x, 0.0)
    e = np.exp(-np.abs(x))
    p = np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    return np.where(finite, p, 0.0).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Final clean-up
# ---------------------------------------------------------------------------------------------


def finalize_frames(
    cam_from_world: np.ndarray,
    K: np.ndarray,
    depth: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray | None = None,
    min_confidence: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Enforce the contract's no-estimate and unregistered conventions.

    A pixel keeps its estimate when its depth is finite and > 0, its confidence is finite and
    > ``min_confidence``, and ``valid`` (e.g. :func:`content_mask`) allows it; otherwise depth
    and confidence are both 0. A frame is registered when its pose and intrinsics are finite,
    both focal lengths are > 0 and at least one pixel keeps an estimate; unregistered frames get
    NaN pose and intrinsics and all-zero depth and confidence.

    Args:
        cam_from_world: [T, 3, 4]; K: [T, 3, 3]; depth, confidence: [T, h, w];
        valid: [T, h, w] or [h, w] bool, or None.

    Returns:
        (cam_from_world float64, K float64, depth float32, confidence float32, registered bool)
    """
    P = np.array(cam_from_world, np.float64)
    Kc = np.array(K, np.float64)
    d = np.asarray(depth, np.float64)
    c = np.asarray(confidence, np.float64)
    keep = np.isfinite(d) & (d > 0) & np.isfinite(c) & (c > min_confidence)
    if valid is not None:
        keep &= np.broadcast_to(np.asarray(valid, bool), keep.shape)
    with np.errstate(invalid="ignore"):
        registered = (
            np.all(np.isfinite(P), axis=(1, 2))
            & np.all(np.isfinite(Kc), axis=(1, 2))
            & (Kc[:, 0, 0] > 0)
            & (Kc[:, 1, 1] > 0)
            & keep.any(axis=(1, 2))
        )
    keep &= registered[:, None, None]
    P[~registered] = np.nan
    Kc[~registered] = np.nan
    d_out = np.where(keep, d, 0.0).astype(np.float32)
    c_out = np.where(keep, c, 0.0).astype(np.float32)
    # float32 rounding must not turn a kept estimate into "no estimate".
    tiny = np.float32(np.finfo(np.float32).tiny)
    c_out = np.where(keep, np.maximum(c_out, tiny), 0.0).astype(np.float32)
    d_out = np.where(keep, np.maximum(d_out, tiny), 0.0).astype(np.float32)
    return P, Kc, d_out, c_out, registered
