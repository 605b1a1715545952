"""Cheap classical global descriptors (no weights, numpy + OpenCV only).

- ``tiny``: the image shrunk to a 16x16 gray thumbnail, zero-mean, unit norm (256-d).
- ``histogram``: a GIST-like mix of a 4x4 grid of gradient-orientation histograms (8 unsigned
  orientations, magnitude-weighted, 128-d), an HSV colour histogram (8 hue x 4 saturation x
  4 value, 128-d) and an 8x8 gray thumbnail (64-d); each block L2-normalised, signed square root,
  concatenated and L2-normalised (320-d).

Images are resized to a fixed square working size ignoring aspect ratio, so images of any size
(tiny ones upsampled) give comparable descriptors.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.descriptors.base import l2_normalize, signed_sqrt
from merg3r_flow.imageio import resize_to


class TinyOptions(BaseModel):
    """Options of the ``tiny`` backend: ``side`` is the thumbnail side in pixels (D = side^2)."""

    model_config = ConfigDict(extra="forbid")

    side: int = Field(default=16, ge=2, le=64)
    batch_size: int = Field(default=64, ge=1)


class HistogramOptions(BaseModel):
    """Options of the ``histogram`` backend.

    Attributes:
        work_side: square working resolution in pixels.
        grid: cells per side of the gradient-orientation grid.
        orientations: unsigned orientation bins per cell.
        batch_size: images per describe call.
    """

    model_config = ConfigDict(extra="forbid")

    work_side: int = Field(default=64, ge=16, le=512)
    grid: int = Field(default=4, ge=1, le=16)
    orientations: int = Field(default=8, ge=2, le=32)
    batch_size: int = Field(default=64, ge=1)


def _gray(image: np.ndarray) -> np.ndarray:
    """RGB uint8 [H, W, 3] -> float32 luma [H, W] in 0..1 (Rec. 601 weights)."""
    rgb = image.astype(np.float32) / 255.0
    return rgb @ np.array([0.299, 0.587, 0.114], np.float32)


def tiny_descriptor(image: np.ndarray, side: int = 16) -> np.ndarray:
    """16x16 (``side`` x ``side``) gray thumbnail of an RGB uint8 image, zero-mean, unit norm."""
    small = resize_to(image, (side, side))
    v = _gray(small).reshape(-1)
    return l2_normalize(v - v.mean())


def gradient_histogram(gray: np.ndarray, grid: int, orientations: int) -> np.ndarray:
    """Magnitude-weighted unsigned orientation histograms on a ``grid x grid`` layout.

    Args:
        gray: float32 [S, S] image.
    Returns:
        float32 [grid * grid * orientations], each cell's histogram L2-normalised.
    """
    import cv2

    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    ang = np.mod(np.arctan2(gy, gx), np.pi)
    bins = np.minimum((ang / np.pi * orientations).astype(np.int64), orientations - 1)
    s = gray.shape[0]
    cell = (np.arange(s) * grid) // s
    cell_id = cell[:, None] * grid + cell[None, :]
    idx = cell_id * orientations + bins
    hist = np.bincount(idx.ravel(), weights=mag.ravel(), minlength=grid * grid * orientations)
    hist = hist.reshape(grid * grid, orientations).astype(np.float32)
    return l2_normalize(hist, axis=1).reshape(-1)


def hsv_histogram(image: np.ndarray) -> np.ndarray:
    """8 x 4 x 4 (hue, saturation, value) histogram of an RGB uint8 image, L1 then sqrt."""
    import cv2

    hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV)
    h = np.minimum(hsv[..., 0].astype(np.int64) * 8 // 180, 7)
    s = hsv[..., 1].astype(np.int64) * 4 // 256
    v = hsv[..., 2].astype(np.int64) * 4 // 256
    hist = np.bincount(((h * 4 + s) * 4 + v).ravel(), minlength=128).astype(np.float32)
    return np.sqrt(hist / max(hist.sum(), 1.0))


def histogram_descriptor(image: np.ndarray, options: HistogramOptions) -> np.ndarray:
    """The ``histogram`` descriptor of one RGB uint8 image (see module doc), float32 [D]."""
    work = resize_to(image, (options.work_side, options.work_side))
    grad = gradient_histogram(_gray(work), options.grid, options.orientations)
    colour = l2_normalize(hsv_histogram(work))
    thumb = tiny_descriptor(work, 8)
    parts = [l2_normalize(signed_sqrt(grad)), colour, thumb]
    return l2_normalize(np.concatenate(parts))


class TinyBackend:
    """``tiny``: gray thumbnail descriptor (see module doc)."""

    name = "tiny"
    device = "cpu"
    needs_fit = False

    def __init__(self, options: TinyOptions | None = None) -> None:
        self.options = options or TinyOptions()
        self.dimension = self.options.side**2
        self.batch_size = self.options.batch_size
        self.max_side: int | None = 256

    def fit(self, images: Sequence[np.ndarray]) -> None:
        """No statistics needed."""

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """float32 [B, side^2] unit rows."""
        out = [tiny_descriptor(im, self.options.side) for im in images]
        return np.stack(out).astype(np.float32) if out else np.zeros((0, self.dimension), "f4")


class HistogramBackend:
    """``histogram``: gradient-orientation + colour histogram + thumbnail (see module doc)."""

    name = "histogram"
    device = "cpu"
    needs_fit = False

    def __init__(self, options: HistogramOptions | None = None) -> None:
        self.options = options or HistogramOptions()
        o = self.options
        self.dimension = o.grid * o.grid * o.orientations + 128 + 64
        self.batch_size = o.batch_size
        self.max_side: int | None = 512

    def fit(self, images: Sequence[np.ndarray]) -> None:
        """No statistics needed."""

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """float32 [B, D] unit rows."""
        out = [histogram_descriptor(im, self.options) for im in images]
        return np.stack(out).astype(np.float32) if out else np.zeros((0, self.dimension), "f4")
