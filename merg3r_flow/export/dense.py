"""The dense cloud: every registered frame's depth lifted with its refined camera, streamed.

Per frame (one at a time, so memory does not grow with the number of frames):

1. the depth grid of the frame's primary subset (prediction pixels, OpenCV centres), every
   ``stride``-th pixel, in world units (``depth * s``, the subset's Sim(3) scale);
2. kept where depth and confidence are positive and finite, the confidence is at least the
   frame's ``confidence_percentile``-th percentile (of its valid pixels) and at least
   ``min_confidence``, and the pixel maps inside the original image;
3. each kept pixel is mapped to original pixels (``orig = A^-1 (pred - b)`` with
   ``pred_from_orig = [A | b]``), back-projected with the REFINED intrinsics (SIMPLE_RADIAL
   ``k1`` undistorted) and lifted to the world with the refined ``cam_from_world``:
   ``X_world = R^T (z K^-1 [x, y, 1] - t)``;
4. coloured from the original image at the nearest original pixel;
5. added to a :class:`~merg3r_flow.export.voxel.VoxelAccumulator` (bounded voxel map).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.errors import InputError
from merg3r_flow.export.inputs import RefinedCameras
from merg3r_flow.export.voxel import DenseCloud, VoxelAccumulator
from merg3r_flow.geometry.cameras import undistort_simple_radial


class DenseOptions(BaseModel):
    """Options of the dense cloud (see the module doc)."""

    model_config = ConfigDict(extra="forbid")

    stride: int = Field(1, ge=1, description="pixel step on the depth grid")
    confidence_percentile: float | None = Field(
        50.0, ge=0.0, lt=100.0, description="per-frame confidence percentile kept (None: all)"
    )
    min_confidence: float = Field(0.0, ge=0.0, description="absolute confidence floor")
    max_points: int = Field(2_000_000, ge=1, description="point budget of the cloud")
    voxel_size: float | None = Field(None, gt=0.0, description="voxel edge (None: automatic)")


@dataclass(frozen=True)
class FrameCamera:
    """A refined camera: ``cam_from_world`` [3, 4], ``K`` [3, 3] (original pixels, OpenCV
    centres), SIMPLE_RADIAL ``k1`` (0: pinhole), original ``width`` x ``height`` pixels."""

    cam_from_world: np.ndarray
    K: np.ndarray
    k1: float
    width: int
    height: int


@dataclass(frozen=True)
class DenseFrame:
    """One frame's lifted points: ``xyz`` [M, 3] float64 world, ``rgb`` [M, 3] uint8,
    ``confidence`` [M] float32; ``has_depth`` False when the frame had no depth map."""

    image_id: int
    xyz: np.ndarray
    rgb: np.ndarray
    confidence: np.ndarray
    has_depth: bool = True

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def frame_camera(cameras: RefinedCameras, row: int) -> FrameCamera:
    """The :class:`FrameCamera` of row ``row`` of the BA cameras."""
    return FrameCamera(
        cam_from_world=cameras.cam_from_world[row],
        K=cameras.K[row],
        k1=float(cameras.k1[row]),
        width=int(cameras.width[row]),
        height=int(cameras.height[row]),
    )


def _rows_times(x: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``M @ x_i`` for each row of ``x`` [n, k] (``M`` [m, k]): [n, m]. An einsum, not ``@``:
    BLAS on a thin [n, 3] operand is slow (and threads for nothing)."""
    return np.einsum("mk,nk->nm", M, x)


def lift_depth(
    view: Any,
    camera: FrameCamera,
    stride: int = 1,
    confidence_percentile: float | None = 50.0,
    min_confidence: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lift one depth map with a refined camera (steps 1-3 of the module doc).

    Args:
        view: a :class:`~merg3r_flow.matching.verify.DepthView` (``depth`` [h, w] subset units,
            ``pred_from_orig`` [2, 3], ``depth_scale``, optional ``confidence`` [h, w]).
        camera: the refined camera.
        stride: pixel step on the depth grid.
        confidence_percentile: per-frame percentile of the valid confidences kept (None: all).
        min_confidence: absolute confidence floor.

    Returns:
        ``xyz`` [M, 3] float64 world points, ``xy`` [M, 2] float64 their original pixels
        (OpenCV centres), ``confidence`` [M] float32.
    """
    depth = np.asarray(view.depth, np.float32)
    d = depth[::stride, ::stride]
    if view.confidence is None:
        c = np.ones_like(d)
    else:
        c = np.asarray(view.confidence, np.float32)[::stride, ::stride]
    valid = np.isfinite(d) & (d > 0) & np.isfinite(c) & (c > 0)
    threshold = float(min_confidence)
    if confidence_percentile is not None and valid.any():
        threshold = max(threshold, float(np.percentile(c[valid], confidence_percentile)))
    keep = valid & (c >= threshold)
    rows, cols = np.nonzero(keep)
    pred = np.stack([cols, rows], axis=1).astype(np.float64) * stride
    affine = np.asarray(view.pred_from_orig, np.float64)
    xy = _rows_times(pred - affine[:, 2], np.linalg.inv(affine[:, :2]))
    inside = (
        (xy[:, 0] >= -0.5)
        & (xy[:, 0] < camera.width - 0.5)
        & (xy[:, 1] >= -0.5)
        & (xy[:, 1] < camera.height - 0.5)
    )
    xy = xy[inside]
    z = d[keep][inside].astype(np.float64) * float(view.depth_scale)
    conf = c[keep][inside]
    K = np.asarray(camera.K, np.float64)
    homogeneous = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    normalised = _rows_times(homogeneous, np.linalg.inv(K))[:, :2]
    normalised = undistort_simple_radial(normalised, camera.k1)
    cam = np.concatenate([normalised * z[:, None], z[:, None]], axis=1)
    pose = np.asarray(camera.cam_from_world, np.float64)
    xyz = _rows_times(cam - pose[:, 3], pose[:, :3].T)  # R^T (X_cam - t)
    return xyz, xy, conf.astype(np.float32)


def iter_frames(
    cameras: RefinedCameras,
    depth_of: Callable[[int], Any],
    image_of: Callable[[int], np.ndarray] | None,
    options: DenseOptions,
) -> Iterator[DenseFrame]:
    """Yield each registered frame's :class:`DenseFrame`, one at a time, by ascending image id.

    Args:
        cameras: the refined cameras.
        depth_of: image id -> its DepthView, or None (no depth: an empty frame is yielded).
        image_of: image id -> the original RGB image [H, W, 3] uint8 for colours (None: grey
            128).
        options: stride and confidence filter.

    Raises:
        InputError: an image's size differs from its camera's.
    """
    from merg3r_flow.tracks import sample_colours

    for row, image_id in enumerate(cameras.image_ids.tolist()):
        view = depth_of(image_id)
        if view is None:
            empty = np.zeros((0, 3))
            yield DenseFrame(image_id, empty, empty.astype(np.uint8), np.zeros(0, np.float32),
                             has_depth=False)  # fmt: skip
            continue
        camera = frame_camera(cameras, row)
        xyz, xy, conf = lift_depth(
            view, camera, options.stride, options.confidence_percentile, options.min_confidence
        )
        if image_of is None:
            rgb = np.full((len(xyz), 3), 128, np.uint8)
        else:
            image = image_of(image_id)
            if image.shape[:2] != (camera.height, camera.width):
                raise InputError(
                    f"image {image_id}: the file is {image.shape[1]}x{image.shape[0]} but its "
                    f"camera is {camera.width}x{camera.height}; was it replaced? rerun the "
                    "pipeline from embed"
                )
            rgb = sample_colours(image, xy)
        yield DenseFrame(image_id, xyz, rgb, conf)


@dataclass(frozen=True)
class DenseResult:
    """The cloud and what streaming it did."""

    cloud: DenseCloud
    frames: int
    frames_without_depth: int
    points_in: int
    dropped: int
    coarsenings: int
    peak_rows: int


def build_dense(frames: Iterable[DenseFrame], accumulator: VoxelAccumulator) -> DenseResult:
    """Add every frame to ``accumulator`` as it arrives; the de-duplicated cloud.

    ``frames`` is consumed lazily, one frame at a time; ``peak_rows`` is the most rows the
    accumulator held after any frame (bounded by its budget plus its flush size and a frame).
    """
    lifted = without = peak = 0
    for frame in frames:
        if not frame.has_depth:
            without += 1
            continue
        accumulator.add(frame.xyz, frame.rgb, frame.confidence)
        lifted += 1
        peak = max(peak, accumulator.stored_rows)
    cloud = accumulator.finish()
    return DenseResult(
        cloud=cloud,
        frames=lifted,
        frames_without_depth=without,
        points_in=accumulator.points_in,
        dropped=accumulator.dropped,
        coarsenings=accumulator.coarsenings,
        peak_rows=max(peak, len(cloud)),
    )


def sample_spacing(
    cameras: RefinedCameras,
    depth_of: Callable[[int], Any],
    stride: int = 1,
    max_frames: int = 32,
) -> float | None:
    """Typical world spacing of adjacent depth samples: over up to ``max_frames`` evenly spaced
    frames, the median of ``median(z) * stride / (f * a)`` where ``f = sqrt(fx fy)`` (original
    pixels) and ``a = sqrt|det A|`` (prediction pixels per original pixel). None without
    depth."""
    n = len(cameras)
    if n == 0:
        return None
    rows = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(np.int64))
    spacing = []
    for row in rows.tolist():
        view = depth_of(int(cameras.image_ids[row]))
        if view is None:
            continue
        d = np.asarray(view.depth, np.float64)
        d = d[np.isfinite(d) & (d > 0)]
        if d.size == 0:
            continue
        a = np.sqrt(abs(np.linalg.det(np.asarray(view.pred_from_orig, np.float64)[:, :2])))
        f = np.sqrt(cameras.K[row, 0, 0] * cameras.K[row, 1, 1])
        spacing.append(float(np.median(d)) * float(view.depth_scale) * stride / (f * a))
    return float(np.median(spacing)) if spacing else None
