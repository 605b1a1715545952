"""Plane-sweep stereo on the CPU (torch): one reference frame against a few source frames.

For each of ``D`` depth hypotheses (fronto-parallel planes of the reference camera, uniform in
inverse depth), every reference pixel's ray is cut at that depth, the 3D point is projected
into each source frame (pinhole ``K`` with COLMAP's SIMPLE_RADIAL ``k1``) and the source image
is sampled there (bilinear). The match of a hypothesis is the zero-mean normalised
cross-correlation (NCC) of a ``(2r + 1)^2`` window of the reference image with the warped
source window; per pixel the NCCs of the ``top_k`` best sources are averaged (robust to a
source that is occluded there). The best hypothesis wins, refined to sub-step by a parabola in
inverse depth. The hypotheses are either planes shared by all pixels or a per-pixel band (the
refinement step of a coarse-to-fine sweep); the warp is the same.

Conventions: images are grey [h, w] float32 in [0, 1] on one common grid; pixel coordinates
are OpenCV centres (the top-left pixel's centre is (0, 0)); ``src_from_ref`` [S, 3, 4] maps
reference-camera points to source-camera points; depth is z-depth in the subset's units.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as tf

#: NCC of a window where a warped sample is missing (outside the source image, behind it, or on
#: its padding): the worst score, so that such a source never wins a pixel.
INVALID_NCC = -1.0


def box_mean(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean of each ``(2 radius + 1)^2`` window of ``x`` [N, C, h, w] (windows are cut at the
    border and averaged over the pixels they cover): a depthwise box convolution (much faster
    on the CPU than ``avg_pool2d``) divided by the window's pixel count."""
    k = 2 * radius + 1
    n, c, h, w = x.shape
    ones = torch.ones(n * c, 1, k, k, dtype=x.dtype)
    # every image its own group of one batch: the fast depthwise path wants many channels
    total = tf.conv2d(x.reshape(1, n * c, h, w), ones, padding=radius, groups=n * c)
    count = tf.conv2d(torch.ones(1, 1, h, w, dtype=x.dtype), ones[:1], padding=radius)
    return (total / count).reshape(n, c, h, w)


def project(
    x_cam: torch.Tensor, K: torch.Tensor, k1: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixels and z of camera-frame points.

    Args:
        x_cam: [..., N, 3] points in the camera frame.
        K: [..., 3, 3] pinhole intrinsics (broadcast over ``N``).
        k1: [...] SIMPLE_RADIAL coefficient (``x_d = x (1 + k1 |x|^2)``, normalised coords).

    Returns:
        ``uv`` [..., N, 2] OpenCV pixels (NaN-free: points at z <= 0 get a far-away pixel) and
        ``z`` [..., N].
    """
    z = x_cam[..., 2]
    safe = torch.where(z > 1e-9, z, torch.full_like(z, 1e-9))
    xn = x_cam[..., :2] / safe[..., None]
    r2 = (xn * xn).sum(-1, keepdim=True)
    xn = xn * (1.0 + k1[..., None, None] * r2)
    uv = torch.einsum("...ij,...nj->...ni", K[..., :2, :2], xn) + K[..., None, :2, 2]
    uv = torch.where((z > 1e-9)[..., None], uv, torch.full_like(uv, -1e6))
    return uv, z


def inverse_depth_planes(near: float, far: float, num: int) -> np.ndarray:
    """[num] depths from ``near`` to ``far``, uniform in inverse depth (float64)."""
    return 1.0 / np.linspace(1.0 / near, 1.0 / far, num)


def sweep(
    ref: torch.Tensor,
    sources: torch.Tensor,
    rays: torch.Tensor,
    src_from_ref: torch.Tensor,
    K_src: torch.Tensor,
    k1_src: torch.Tensor,
    depths: torch.Tensor,
    radius: int = 2,
    top_k: int = 2,
    chunk: int = 8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The best depth and its score for every reference pixel.

    Args:
        ref: [h, w] reference image (NaN on padding).
        sources: [S, h, w] source images on the same grid (NaN on padding).
        rays: [h, w, 2] undistorted normalised reference rays (``x / z``, ``y / z``).
        src_from_ref: [S, 3, 4].
        K_src: [S, 3, 3]; ``k1_src`` [S].
        depths: [D] hypotheses shared by every pixel (planes), or [D, h, w] per pixel (a band
            around an earlier estimate), ordered monotonically in inverse depth; 0 or
            negative entries of a per-pixel band are invalid.
        radius: NCC window radius (pixels).
        top_k: sources averaged per pixel (the best ``top_k`` NCCs).
        chunk: hypotheses evaluated at once (memory ~ ``chunk * S * h * w`` floats x 6).

    Returns:
        ``depth`` [h, w] (0 where no hypothesis was valid) and ``score`` [h, w] in [-1, 1]
        (the averaged NCC of the winner, :data:`INVALID_NCC` where none).
    """
    h, w = ref.shape
    S = sources.shape[0]
    k = max(1, min(top_k, S))
    n = h * w
    ref_valid = torch.isfinite(ref)
    r = torch.where(ref_valid, ref, 0.0)
    ref_stats = box_mean(torch.stack([r, r * r, ref_valid.float()])[None], radius)[0]
    mean_r = ref_stats[0]
    var_r = (ref_stats[1] - mean_r**2).clamp_min(0.0)
    ref_window_ok = ref_stats[2] > 0.999
    # value and validity sampled together: a sample touching padding or the outside is invalid
    valid_src = torch.isfinite(sources)
    src2 = torch.stack([torch.where(valid_src, sources, 0.0), valid_src.float()], dim=1)
    ray3 = torch.cat([rays.reshape(n, 2), torch.ones(n, 1, dtype=rays.dtype)], dim=1)
    R = src_from_ref[:, :, :3]
    t = src_from_ref[:, :, 3]
    scores = torch.empty(len(depths), h, w, dtype=ref.dtype)
    per_pixel = depths.dim() == 3
    planes = depths.reshape(len(depths), n) if per_pixel else depths[:, None]
    # R (d ray) + t = d (R ray) + t: the rays are rotated once per source
    rotated = torch.einsum("sij,nj->sin", R, ray3)  # [S, 3, n]
    # grid_sample's coordinates (align_corners: -1 and 1 are the outer pixel centres) of a
    # pixel are an affine map of it: fold K into that map once
    sx, sy = 2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)
    gxx, gxy, gx0 = (K_src[:, 0, 0] * sx), (K_src[:, 0, 1] * sx), (K_src[:, 0, 2] * sx - 1.0)
    gyy, gy0 = (K_src[:, 1, 1] * sy), (K_src[:, 1, 2] * sy - 1.0)
    col = (slice(None), None, None)  # [S] -> [S, 1, 1]
    for start in range(0, len(depths), chunk):
        d = planes[start : start + chunk][None]  # [1, c, 1] or [1, c, n]
        c = d.shape[1]
        X = rotated[:, None, 0] * d + t[:, 0][col]  # [S, c, n]
        Y = rotated[:, None, 1] * d + t[:, 1][col]
        Z = rotated[:, None, 2] * d + t[:, 2][col]
        front = Z > 1e-9
        inv_z = 1.0 / torch.where(front, Z, 1.0)
        xn, yn = X * inv_z, Y * inv_z
        radial = 1.0 + k1_src[col] * (xn * xn + yn * yn)
        xn, yn = xn * radial, yn * radial
        gx = torch.where(front, gxx[col] * xn + gxy[col] * yn + gx0[col], -10.0)
        gy = torch.where(front, gyy[col] * yn + gy0[col], -10.0)
        grid = torch.stack([gx, gy], dim=-1).reshape(S, c * n, 1, 2)
        warped = tf.grid_sample(
            src2, grid, mode="bilinear", padding_mode="zeros", align_corners=True
        )[..., 0]  # [S, 2, c n]
        ok = (warped[:, 1] > 0.999).float()
        s = (warped[:, 0] * ok).reshape(S * c, h, w)
        ok = ok.reshape(S * c, h, w)
        stats = box_mean(torch.stack([s, s * s, s * r, ok], dim=1), radius)
        mean_s = stats[:, 0]
        var_s = (stats[:, 1] - mean_s**2).clamp_min(0.0)
        cov = stats[:, 2] - mean_s * mean_r
        ncc = (cov * torch.rsqrt(var_s * var_r + 1e-8)).clamp(-1.0, 1.0)
        ncc = torch.where((stats[:, 3] > 0.999) & ref_window_ok, ncc, INVALID_NCC)
        best = torch.topk(ncc.reshape(S, c, h, w), k, dim=0).values.mean(dim=0)
        if per_pixel:
            best = torch.where(d.reshape(c, h, w) > 0, best, INVALID_NCC)
        scores[start : start + c] = best
    score, index = scores.max(dim=0)
    inv = (1.0 / depths.clamp_min(1e-12)).reshape(len(depths), -1)  # [D, 1] or [D, n]
    inv = inv.expand(len(depths), n).reshape(len(depths), h, w)
    # parabola through the scores of the neighbouring hypotheses, in inverse depth
    lo = (index - 1).clamp_min(0)
    hi = (index + 1).clamp_max(len(depths) - 1)
    s0 = scores.gather(0, lo[None])[0]
    s2 = scores.gather(0, hi[None])[0]
    curvature = s0 - 2.0 * score + s2
    inner = (index > 0) & (index < len(depths) - 1) & (curvature < 0)
    inner &= (s0 > INVALID_NCC) & (s2 > INVALID_NCC)
    offset = torch.where(inner, 0.5 * (s0 - s2) / torch.where(inner, curvature, -1.0), 0.0)
    offset = offset.clamp(-0.5, 0.5)
    inv_lo, inv_hi = inv.gather(0, lo[None])[0], inv.gather(0, hi[None])[0]
    step = torch.where(inner, (inv_hi - inv_lo) / 2.0, torch.zeros_like(score))
    inv_best = inv.gather(0, index[None])[0] + offset * step
    depth = torch.where(
        (score > INVALID_NCC) & (inv_best > 0), 1.0 / inv_best.clamp_min(1e-12), 0.0
    )
    textured = var_r > 1e-5
    keep = ref_valid & textured & (score > INVALID_NCC)
    return torch.where(keep, depth, 0.0), torch.where(keep, score, INVALID_NCC)
