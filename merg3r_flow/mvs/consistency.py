"""Geometric consistency of per-frame depth maps (the check that turns NCC winners into depth
one can trust).

A reference pixel with depth ``d`` is lifted to 3D, projected into a source frame, the source's
own depth is read at that pixel (nearest), lifted from the source and projected back into the
reference. The pixel agrees with that source when the round trip lands within
``max_reprojection_px`` of where it started and at a depth within ``max_relative_depth`` of
``d``. Conventions as in :mod:`merg3r_flow.mvs.plane_sweep`.
"""

from __future__ import annotations

import torch

from merg3r_flow.mvs.plane_sweep import project


def relative_pose(a_from_world: torch.Tensor, b_from_world: torch.Tensor) -> torch.Tensor:
    """[3, 4] ``b_from_a`` of two world-to-camera [3, 4] poses."""
    Ra, ta = a_from_world[:, :3], a_from_world[:, 3]
    Rb, tb = b_from_world[:, :3], b_from_world[:, 3]
    R = Rb @ Ra.T
    return torch.cat([R, (tb - R @ ta)[:, None]], dim=1)


def consistent_views(
    depth_ref: torch.Tensor,
    rays_ref: torch.Tensor,
    depth_src: torch.Tensor,
    rays_src: torch.Tensor,
    src_from_ref: torch.Tensor,
    K_ref: torch.Tensor,
    k1_ref: torch.Tensor,
    K_src: torch.Tensor,
    k1_src: torch.Tensor,
    max_reprojection_px: float = 1.0,
    max_relative_depth: float = 0.01,
) -> torch.Tensor:
    """Per reference pixel, how many sources agree with its depth.

    Args:
        depth_ref: [h, w] reference depth (0: none).
        rays_ref: [h, w, 2] undistorted normalised rays of the reference pixels.
        depth_src: [S, h, w] source depths (0: none); ``rays_src`` [S, h, w, 2] their rays.
        src_from_ref: [S, 3, 4].
        K_ref: [3, 3], ``k1_ref`` [] (a 0-d tensor); ``K_src`` [S, 3, 3], ``k1_src`` [S].
        max_reprojection_px: round-trip pixel error allowed (reference pixels).
        max_relative_depth: round-trip depth error allowed, relative to ``depth_ref``.

    Returns:
        [h, w] int64 count of agreeing sources (0 where ``depth_ref`` is 0).
    """
    h, w = depth_ref.shape
    S = depth_src.shape[0]
    n = h * w
    d = depth_ref.reshape(n)
    X_ref = torch.cat([rays_ref.reshape(n, 2), torch.ones(n, 1, dtype=d.dtype)], dim=1) * d[:, None]
    R, t = src_from_ref[:, :, :3], src_from_ref[:, :, 3]
    x_src = torch.einsum("sij,nj->sni", R, X_ref) + t[:, None, :]  # [S, n, 3]
    uv_src, z_src = project(x_src, K_src, k1_src)
    col = torch.floor(uv_src[..., 0] + 0.5).long()
    row = torch.floor(uv_src[..., 1] + 0.5).long()
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (z_src > 0)
    flat = torch.where(inside, row * w + col, torch.zeros_like(col))
    d_src = torch.gather(depth_src.reshape(S, n), 1, flat)
    r_src = torch.gather(rays_src.reshape(S, n, 2), 1, flat[..., None].expand(S, n, 2))
    X_src = torch.cat([r_src, torch.ones(S, n, 1, dtype=d.dtype)], dim=2) * d_src[..., None]
    # back into the reference: ref = R^T (src - t)
    X_back = torch.einsum("sji,snj->sni", R, X_src - t[:, None, :])
    uv_back, z_back = project(X_back, K_ref[None].expand(S, 3, 3), k1_ref.expand(S))
    pix = torch.stack(
        torch.meshgrid(
            torch.arange(w, dtype=d.dtype), torch.arange(h, dtype=d.dtype), indexing="xy"
        ),
        dim=-1,
    ).reshape(1, n, 2)
    err_px = torch.linalg.norm(uv_back - pix, dim=-1)
    err_depth = (z_back - d[None]).abs() / d.clamp_min(1e-12)[None]
    agree = (
        inside
        & (d_src > 0)
        & (d[None] > 0)
        & (err_px <= max_reprojection_px)
        & (err_depth <= max_relative_depth)
    )
    return agree.sum(dim=0).reshape(h, w)
