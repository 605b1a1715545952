"""Dense depth and confidence for every registered frame of a subset from its sparse model.

The classical backend's own multi-view stereo (no neural model, no CUDA): for each registered
frame, the ``num_source_views`` frames that share most well-triangulated sparse points with it
(:mod:`merg3r_flow.mvs.views`), a plane sweep over the depth range of the frame's own sparse
points (:mod:`merg3r_flow.mvs.plane_sweep`) at the stereo grid (the prediction grid downscaled
by a whole factor to at most ``max_side``; with ``coarse_to_fine``, the default, the planes are
swept at half that grid and each pixel then tries ``refine_depths`` hypotheses around its
coarse depth at the full grid: about a third of the time, sparser but more exact, see
BENCHMARKS.md), then a geometric round-trip check against the sources' depths
(:mod:`merg3r_flow.mvs.consistency`). The result fills the backend contract's ``depth`` /
``confidence`` [T, h, w] (prediction pixels): a pixel keeps its sparse depth where a sparse
point landed, else the dense depth where at least ``min_consistent_views`` sources agreed,
else 0. Dense confidence is ``(ncc - min_ncc) / (1 - min_ncc)`` times the fraction of sources
that agreed, in (0, 1] like the sparse points' confidence.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    import torch

from merg3r_flow.geometry.cameras import undistort_simple_radial


class MvsOptions(BaseModel):
    """Options of the classical backend's dense depth (``backend_options.dense``)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(
        False,
        description="estimate dense depth by plane-sweep stereo on the CPU (off: depth is the "
        "sparse triangulated points only; cost and accuracy in BENCHMARKS.md)",
    )
    max_side: int = Field(
        192,
        ge=16,
        le=4096,
        description="longest side (px) of the stereo grid (at most the "
        "prediction grid of depth_max_side, by a whole factor)",
    )
    num_depths: int = Field(64, ge=4, le=512, description="depth hypotheses per frame")
    num_source_views: int = Field(4, ge=1, le=16, description="source frames per frame")
    top_k: int = Field(2, ge=1, le=16, description="best source NCCs averaged per pixel")
    window_radius: int = Field(2, ge=1, le=7, description="NCC window radius (px)")
    min_ncc: float = Field(0.5, ge=-1.0, lt=1.0, description="least averaged NCC kept")
    min_consistent_views: int = Field(
        1, ge=0, description="sources whose depth must agree with a pixel's (round trip)"
    )
    max_reprojection_px: float = Field(
        1.0, gt=0.0, description="round-trip pixel error allowed (stereo-grid px)"
    )
    max_relative_depth: float = Field(
        0.01, gt=0.0, description="round-trip depth error allowed, relative"
    )
    min_angle_deg: float = Field(
        3.0, gt=0.0, description="triangulation angle below which a source view scores less"
    )
    max_angle_deg: float = Field(
        30.0, gt=0.0, description="triangulation angle above which a source view scores less"
    )
    min_points: int = Field(
        10, ge=2, description="fewest sparse points a frame must observe (its depth range)"
    )
    coarse_to_fine: bool = Field(
        True,
        description="sweep the num_depths planes at half the stereo grid, then refine_depths "
        "per-pixel hypotheses around that estimate at the full grid (about half the work)",
    )
    refine_depths: int = Field(
        12, ge=3, le=128, description="coarse_to_fine: hypotheses per pixel at the full grid"
    )


@dataclass(frozen=True)
class SparseInput:
    """What the stereo reads of a subset's sparse reconstruction (prediction pixels).

    Attributes:
        registered: [T] bool.
        cam_from_world: [T, 3, 4] (NaN where unregistered).
        K: [T, 3, 3] pinhole intrinsics in prediction pixels; ``k1`` [T] SIMPLE_RADIAL.
        points: [P, 3] sparse points; ``obs_frame`` / ``obs_point`` [M] their observations.
    """

    registered: np.ndarray
    cam_from_world: np.ndarray
    K: np.ndarray
    k1: np.ndarray
    points: np.ndarray
    obs_frame: np.ndarray
    obs_point: np.ndarray


def stereo_factor(h: int, w: int, max_side: int) -> int:
    """Whole downscale factor from the prediction grid (h x w) to the stereo grid."""
    return max(1, math.ceil(max(h, w) / max_side))


def block_mean(image: np.ndarray, f: int) -> np.ndarray:
    """[ceil(h / f), ceil(w / f)] mean of each f x f block of ``image`` [h, w] (NaN where a
    block holds a NaN: padding stays padding)."""
    h, w = image.shape
    H, W = math.ceil(h / f), math.ceil(w / f)
    padded = np.full((H * f, W * f), np.nan, np.float32)
    padded[:h, :w] = image
    return padded.reshape(H, f, W, f).mean(axis=(1, 3))


def grid_rays(K: np.ndarray, k1: float, h: int, w: int) -> np.ndarray:
    """[h, w, 2] undistorted normalised rays of the pixel centres of an h x w grid (OpenCV
    centres) under pinhole ``K`` [3, 3] with SIMPLE_RADIAL ``k1``."""
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)], axis=1)
    xn = pix @ np.linalg.inv(K).T
    return undistort_simple_radial(xn[:, :2], float(k1)).reshape(h, w, 2)


def grid_from_finer(f: int) -> np.ndarray:
    """[3, 3] map from a grid's pixels to those of the grid ``f`` times coarser (its f x f
    blocks): the contract's resize affine at scale 1 / f (OpenCV centres)."""
    from merg3r_flow.backends.base import affine3, resize_crop_affine

    return affine3(resize_crop_affine(1.0 / f, 1.0 / f))


def block_repeat(x: torch.Tensor, f: int, h: int, w: int) -> torch.Tensor:
    """[h, w] of a coarse grid ``x`` [ceil(h / f), ceil(w / f)]: each cell repeated over its
    f x f block, cut to h x w (the inverse layout of :func:`block_mean`)."""
    return x.repeat_interleave(f, dim=0).repeat_interleave(f, dim=1)[:h, :w]


def refinement_band(
    coarse: torch.Tensor, planes: torch.Tensor, num: int, h: int, w: int
) -> torch.Tensor:
    """[num, h, w] per-pixel depth hypotheses of the full grid around a coarse estimate.

    Args:
        coarse: [ceil(h / 2), ceil(w / 2)] depth of the half grid (0: none).
        planes: [D] the planes the coarse sweep tried (their inverse-depth step sets the band:
            +- 1.5 steps around each pixel's coarse inverse depth).
        num: hypotheses per pixel.
        h, w: the full grid.

    Returns:
        Depths, 0 where the coarse pixel had none (those pixels get no estimate).
    """
    import torch

    up = block_repeat(coarse, 2, h, w)
    inv_planes = 1.0 / planes
    step = float((inv_planes.max() - inv_planes.min()) / max(len(planes) - 1, 1))
    offsets = torch.linspace(-1.5 * step, 1.5 * step, num, dtype=coarse.dtype)
    inv = torch.where(up > 0, 1.0 / up.clamp_min(1e-12), 0.0)[None] + offsets[:, None, None]
    valid = (up > 0)[None] & (inv > 0)
    return torch.where(valid, 1.0 / inv.clamp_min(1e-12), 0.0)


def load_grey(path: Path, size: tuple[int, int], canvas: tuple[int, int]) -> np.ndarray:
    """[h, w] float32 grey image in [0, 1]: ``path`` EXIF-oriented, resized to ``size``
    (width, height), at the top-left of a ``canvas`` (h, w) with NaN padding."""
    from merg3r_flow.features.sift import LUMINANCE
    from merg3r_flow.imageio import load_rgb, resize_to

    grey = (resize_to(load_rgb(path), size).astype(np.float32) / 255.0) @ LUMINANCE
    out = np.full(canvas, np.nan, np.float32)
    out[: grey.shape[0], : grey.shape[1]] = grey
    return out


def dense_depth_maps(
    paths: Sequence[Path],
    sizes: np.ndarray,
    pred_from_orig: np.ndarray,
    h: int,
    w: int,
    sparse: SparseInput,
    options: MvsOptions,
    report: Callable[[str], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, float | int]]:
    """Dense z-depth and confidence of every registered frame (see the module docstring).

    Args:
        paths: T image files; ``sizes`` [T, 2] their original (width, height).
        pred_from_orig: [T, 2, 3] each image's map onto the prediction grid (a scale, no crop).
        h, w: the prediction grid.
        sparse: the subset's sparse model in prediction pixels.
        options: the stereo options.
        report: receives one-line progress messages.

    Returns:
        ``depth`` [T, h, w] float32 (0: none), ``confidence`` [T, h, w] float32 in [0, 1]
        (0 exactly where depth is 0) from the stereo alone, and ``info`` (frames with dense
        depth, mean share of valid prediction pixels, seconds).
    """
    import torch

    from merg3r_flow.mvs.consistency import consistent_views, relative_pose
    from merg3r_flow.mvs.plane_sweep import INVALID_NCC, inverse_depth_planes, sweep
    from merg3r_flow.mvs.views import select_source_views, view_scores

    start = time.perf_counter()
    t = len(paths)
    f = stereo_factor(h, w, options.max_side)
    H, W = math.ceil(h / f), math.ceil(w / f)
    depth_out = np.zeros((t, h, w), np.float32)
    conf_out = np.zeros((t, h, w), np.float32)
    reg = np.asarray(sparse.registered, bool)
    scores = view_scores(
        sparse.cam_from_world, reg, sparse.points, sparse.obs_frame, sparse.obs_point,
        options.min_angle_deg, options.max_angle_deg,
    )  # fmt: skip
    sources = select_source_views(scores, options.num_source_views)
    # depth range of each frame from the sparse points it observes
    ranges: dict[int, tuple[float, float]] = {}
    for i in np.flatnonzero(reg):
        rows = sparse.obs_point[sparse.obs_frame == i]
        if len(rows) < options.min_points or len(sources[i]) == 0:
            continue
        pose = sparse.cam_from_world[i]
        z = sparse.points[rows] @ pose[:, :3].T[:, 2] + pose[2, 3]
        z = z[z > 0]
        if len(z) < options.min_points:
            continue
        ranges[int(i)] = (float(np.percentile(z, 1)) / 1.25, float(np.percentile(z, 99)) * 1.25)
    refs = sorted(ranges)
    info: dict[str, float | int] = {"dense_frames": 0, "dense_density": 0.0}
    if not refs:
        info["dense_seconds"] = float(time.perf_counter() - start)
        return depth_out, conf_out, info
    needed = sorted({*refs, *(int(j) for i in refs for j in sources[i])})
    K_grid = {j: grid_from_finer(f) @ sparse.K[j] for j in needed}
    k1 = {j: float(sparse.k1[j]) if np.isfinite(sparse.k1[j]) else 0.0 for j in needed}
    images: dict[int, torch.Tensor] = {}
    rays: dict[int, torch.Tensor] = {}
    coarse = options.coarse_to_fine and min(H, W) >= 32
    half: dict[int, torch.Tensor] = {}  # coarse_to_fine: the grid halved
    half_rays: dict[int, torch.Tensor] = {}
    K_half = {j: grid_from_finer(2) @ K_grid[j] for j in needed} if coarse else {}
    for j in needed:
        ow, oh = (int(v) for v in np.asarray(sizes)[j])
        size = (
            max(1, round(ow * pred_from_orig[j][0, 0])),
            max(1, round(oh * pred_from_orig[j][1, 1])),
        )
        grey = block_mean(load_grey(Path(paths[j]), size, (h, w)), f)
        images[j] = torch.from_numpy(grey)
        rays[j] = torch.from_numpy(grid_rays(K_grid[j], k1[j], H, W).astype(np.float32))
        if coarse:
            small = block_mean(grey, 2)
            half[j] = torch.from_numpy(small)
            half_rays[j] = torch.from_numpy(
                grid_rays(K_half[j], k1[j], *small.shape).astype(np.float32)
            )
    poses = {j: torch.from_numpy(sparse.cam_from_world[j].astype(np.float32)) for j in needed}
    depth_grid: dict[int, torch.Tensor] = {}
    score_grid: dict[int, torch.Tensor] = {}
    last = time.perf_counter()
    # per reference: its sources, src_from_ref [S, 3, 4], K_src [S, 3, 3], k1_src [S]
    geometry: dict[int, tuple[list[int], torch.Tensor, torch.Tensor, torch.Tensor]] = {}
    for n, i in enumerate(refs, 1):
        src = [int(j) for j in sources[i]]
        src_from_ref = torch.stack([relative_pose(poses[i], poses[j]) for j in src])
        K_src = torch.from_numpy(np.stack([K_grid[j] for j in src]).astype(np.float32))
        k1_src = torch.tensor([k1[j] for j in src], dtype=torch.float32)
        geometry[i] = (src, src_from_ref, K_src, k1_src)
        planes = torch.from_numpy(
            inverse_depth_planes(*ranges[i], options.num_depths).astype(np.float32)
        )
        if coarse:
            d0, _ = sweep(
                half[i], torch.stack([half[j] for j in src]), half_rays[i], src_from_ref,
                torch.from_numpy(np.stack([K_half[j] for j in src]).astype(np.float32)),
                k1_src, planes, options.window_radius, options.top_k,
            )  # fmt: skip
            planes = refinement_band(d0, planes, options.refine_depths, H, W)
        d, s = sweep(
            images[i], torch.stack([images[j] for j in src]), rays[i], src_from_ref, K_src,
            k1_src, planes, options.window_radius, options.top_k,
        )  # fmt: skip
        keep = s >= options.min_ncc
        depth_grid[i] = torch.where(keep, d, 0.0)
        score_grid[i] = torch.where(keep, s, INVALID_NCC)
        if report is not None and (time.perf_counter() - last > 10.0 or n == len(refs)):
            report(f"dense depth: plane sweep {n}/{len(refs)} frames at {W}x{H}")
            last = time.perf_counter()
    valid_share: list[float] = []
    for i in refs:
        src, src_from_ref, K_src, k1_src = geometry[i]
        swept = torch.tensor([j in depth_grid for j in src])  # sources that are references too
        d = depth_grid[i]
        if options.min_consistent_views > 0:
            if not bool(swept.any()):
                continue
            count = consistent_views(
                d, rays[i], torch.stack([depth_grid[j] for j in src if j in depth_grid]),
                torch.stack([rays[j] for j in src if j in depth_grid]), src_from_ref[swept],
                torch.from_numpy(K_grid[i].astype(np.float32)), torch.tensor(k1[i]),
                K_src[swept], k1_src[swept],
                options.max_reprojection_px, options.max_relative_depth,
            )  # fmt: skip
            agree = count >= options.min_consistent_views
            share = count.float() / len(src)
        else:
            agree = d > 0
            share = torch.ones_like(d)
        quality = ((score_grid[i] - options.min_ncc) / (1.0 - options.min_ncc)).clamp(0.0, 1.0)
        conf = torch.where(agree & (d > 0), (quality * share).clamp_min(1e-6), 0.0)
        dep = torch.where(conf > 0, d, 0.0)
        up_d = block_repeat(dep, f, h, w).numpy()
        up_c = block_repeat(conf, f, h, w).numpy()
        depth_out[i], conf_out[i] = up_d, up_c
        valid_share.append(float(np.mean(up_d > 0)))
    info["dense_frames"] = int(sum(v > 0 for v in valid_share))
    info["dense_density"] = float(np.mean(valid_share)) if valid_share else 0.0
    info["dense_grid"] = f"{W}x{H}"
    info["dense_seconds"] = float(time.perf_counter() - start)
    return depth_out, conf_out, info


def merge_sparse_dense(
    sparse_depth: np.ndarray,
    sparse_conf: np.ndarray,
    dense_depth: np.ndarray,
    dense_conf: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """[T, h, w] depth and confidence: the sparse value where a sparse point landed, else the
    dense one (both 0 where neither)."""
    has_sparse = sparse_depth > 0
    depth = np.where(has_sparse, sparse_depth, dense_depth).astype(np.float32)
    conf = np.where(has_sparse, sparse_conf, dense_conf).astype(np.float32)
    return depth, np.where(depth > 0, conf, 0.0).astype(np.float32)
