"""Surface textures: real photographs (shipped with scikit-image) mixed with procedural noise.

Every surface of a synthetic scene gets its own appearance: a random crop of a photograph,
rotated, flipped and recoloured, blended with multi-scale (1/f) colour and luminance noise, then
mapped onto the surface with its own scale, angle and offset. That gives SIFT/ALIKED-style
features at many scales and no two identical surfaces.

Texture images are stored as uint8 ``[T, S, S, 3]`` (sRGB-ish values, 0..255); a surface maps its
2-D coordinates in metres to texels through ``SurfaceMaps``; lookups use bilinear filtering.
A surface larger than one texture period is cut into cells of one period, and each cell reads
the texture at its own pseudo-random offset (:func:`_cells`), so that no surface repeats itself.
Mirrored repetition did: every point where a horizontal and a vertical fold line cross was a
centre of 180-degree symmetry of the texture, and a camera facing a wall there could be
registered upside down (turned about the wall's normal through that point), with no
reprojection error to tell
(subsets of the 2,000-frame walk, BENCHMARKS.md "The real pipeline at scale").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Literal

import numpy as np

#: scikit-image sample images (bundled with the package, no download) used as texture sources.
PHOTO_NAMES: tuple[str, ...] = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "brick",
    "grass",
    "gravel",
    "camera",
    "coins",
    "moon",
    "hubble_deep_field",
    "retina",
    "immunohistochemistry",
    "cell",
    "clock",
    "page",
)


@cache
def load_photo(name: str) -> np.ndarray:
    """A scikit-image sample photograph as float32 ``[H, W, 3]`` in [0, 1] (grey -> 3 equal)."""
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3].astype(np.float32) / 255.0
    img.setflags(write=False)
    return img


def spectral_noise(rng: np.random.Generator, size: int, channels: int, beta: float) -> np.ndarray:
    """Periodic multi-scale noise with a 1/f^beta power spectrum.

    Args:
        rng: random generator.
        size: side of the square output, in texels.
        channels: number of independent channels.
        beta: spectral exponent; larger is smoother (1 ~ fine grain, 3 ~ blotches).

    Returns:
        float32 ``[size, size, channels]``, zero mean and unit standard deviation per channel.
    """
    white = rng.standard_normal((channels, size, size))
    spec = np.fft.rfft2(white)
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spec *= f ** (-beta / 2.0)
    spec[:, 0, 0] = 0.0
    out = np.fft.irfft2(spec, s=(size, size))
    out /= out.std(axis=(1, 2), keepdims=True) + 1e-12
    return np.ascontiguousarray(out.transpose(1, 2, 0), dtype=np.float32)


def _random_colour(rng: np.random.Generator, value: float) -> np.ndarray:
    """A random saturated-ish RGB colour [3] with roughly the given brightness."""
    import colorsys

    h = rng.uniform(0.0, 1.0)
    s = rng.uniform(0.08, 0.45)
    return np.array(colorsys.hsv_to_rgb(h, s, value), dtype=np.float32)


def make_texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """One unique texture image, uint8 ``[size, size, 3]``.

    A random square crop of a random photograph (random rotation, flip and colour transform)
    blended with low-frequency colour noise and modulated by fine luminance noise.
    """
    import cv2

    photo = load_photo(PHOTO_NAMES[int(rng.integers(len(PHOTO_NAMES)))])
    h, w = photo.shape[:2]
    side = int(min(h, w) * rng.uniform(0.35, 1.0))
    y0 = int(rng.integers(0, h - side + 1))
    x0 = int(rng.integers(0, w - side + 1))
    crop = photo[y0 : y0 + side, x0 : x0 + side]
    crop = np.rot90(crop, int(rng.integers(4)))
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    interp = cv2.INTER_AREA if side > size else cv2.INTER_CUBIC
    tex = cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=interp)

    grey = np.allclose(crop[..., 0], crop[..., 1]) and np.allclose(crop[..., 1], crop[..., 2])
    if grey:
        dark = _random_colour(rng, rng.uniform(0.05, 0.35))
        bright = _random_colour(rng, rng.uniform(0.7, 1.0))
        tex = dark + (bright - dark) * tex[..., :1]
    else:
        mix = np.eye(3, dtype=np.float32) + rng.normal(0.0, 0.12, (3, 3)).astype(np.float32)
        tex = tex @ mix.T

    colour_noise = spectral_noise(rng, size, 3, rng.uniform(2.2, 3.2))
    base = _random_colour(rng, rng.uniform(0.4, 0.8))
    blotch = base + 0.12 * colour_noise
    alpha = rng.uniform(0.15, 0.4)
    tex = (1.0 - alpha) * tex + alpha * blotch
    grain = spectral_noise(rng, size, 1, rng.uniform(0.8, 1.6))
    tex = tex * (1.0 + rng.uniform(0.08, 0.2) * grain)

    lo, hi = np.percentile(tex, [1.0, 99.0])
    target_lo, target_hi = rng.uniform(0.02, 0.15), rng.uniform(0.8, 0.98)
    tex = target_lo + (tex - lo) * (target_hi - target_lo) / max(hi - lo, 1e-6)
    return np.clip(np.rint(tex * 255.0), 0, 255).astype(np.uint8)


def mip_pyramid(images: np.ndarray, min_size: int = 4) -> tuple[np.ndarray, ...]:
    """Box-filtered mip levels of uint8 ``[T, S, S, 3]`` images: level l is ``[T, S/2^l, ...]``."""
    levels = [images]
    while levels[-1].shape[1] // 2 >= min_size:
        a = levels[-1].astype(np.uint16)
        half = (a[:, 0::2, 0::2] + a[:, 1::2, 0::2] + a[:, 0::2, 1::2] + a[:, 1::2, 1::2] + 2) // 4
        levels.append(half.astype(np.uint8))
    return tuple(levels)


@dataclass(frozen=True)
class SurfaceMaps:
    """How each surface maps its 2-D coordinates (metres) onto a texture image.

    Attributes:
        levels: mip pyramid of the texture images; level 0 is uint8 ``[T, S, S, 3]``.
        image_of: int64 ``[F]`` texture image used by surface f.
        texels_per_metre: float32 ``[F]`` scale of surface f.
        cos_sin: float32 ``[F, 2]`` in-plane rotation of the mapping.
        offset: float32 ``[F, 2]`` texel offset.
        tiling: how a texture covers a surface larger than one period: ``cells`` (the
            default, :func:`_cells`) or ``mirrored`` (the renderer before 5be7a13, kept to
            reproduce earlier renders; symmetric under 180 degrees about its fold crossings).
    """

    levels: tuple[np.ndarray, ...]
    image_of: np.ndarray
    texels_per_metre: np.ndarray
    cos_sin: np.ndarray
    offset: np.ndarray
    tiling: Literal["cells", "mirrored"] = "cells"

    @property
    def size(self) -> int:
        """Side S of the level-0 texture images in texels."""
        return int(self.levels[0].shape[1])


def _mirror(x: np.ndarray, n: int) -> np.ndarray:
    """Fold coordinates onto [0, n - 1] by mirrored repetition (``tiling: mirrored``)."""
    period = 2.0 * (n - 1)
    f = np.mod(x, period)
    return np.where(f > n - 1, period - f, f)


def _cells(
    x: np.ndarray, y: np.ndarray, surface: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Fold texel coordinates ``x, y`` [M] of surfaces ``surface`` [M] onto [0, n - 1]: the
    plane is cut into square cells of one period (n - 1 texels) and every (surface, cell) reads
    the texture at its own offset, hashed from the three integers and wrapped inside the
    period; no mirror, rotation or translation of a surface maps its texture onto itself."""
    period = float(n - 1)
    cx = np.floor(x / period).astype(np.int64)
    cy = np.floor(y / period).astype(np.int64)
    h = (cx * 73856093) ^ (cy * 19349663) ^ (surface.astype(np.int64) * 83492791)
    h = (h * 2654435761 + 97531) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * 2246822519) & 0xFFFFFFFF
    h ^= h >> 13
    ox = (h & 0xFFFF).astype(np.float32) * np.float32(period / 65536.0)
    oy = (h >> 16).astype(np.float32) * np.float32(period / 65536.0)
    xs = np.mod(x - cx * period + ox, period)
    ys = np.mod(y - cy * period + oy, period)
    return xs.astype(np.float32), ys.astype(np.float32)


def _bilinear(level: np.ndarray, image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of texel coordinates (x, y) [M] in images ``image`` [M] of one mip level."""
    n = level.shape[1]
    x = np.clip(x, 0.0, n - 1.0)
    y = np.clip(y, 0.0, n - 1.0)
    x0 = np.minimum(x.astype(np.int64), n - 2)
    y0 = np.minimum(y.astype(np.int64), n - 2)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    flat = level.reshape(-1, 3)
    base = image * (n * n) + y0 * n + x0
    # np.take gathers whole rows several times faster than fancy indexing (same values)
    p00 = np.take(flat, base, axis=0).astype(np.float32)
    p01 = np.take(flat, base + 1, axis=0).astype(np.float32)
    p10 = np.take(flat, base + n, axis=0).astype(np.float32)
    p11 = np.take(flat, base + n + 1, axis=0).astype(np.float32)
    top = p00 + (p01 - p00) * fx
    bottom = p10 + (p11 - p10) * fx
    return top + (bottom - top) * fy


def sample_surfaces(
    maps: SurfaceMaps,
    surface: np.ndarray,
    uv: np.ndarray,
    footprint: np.ndarray | None = None,
) -> np.ndarray:
    """Albedo of surface points, trilinearly mip-mapped.

    Args:
        maps: the scene's surface maps.
        surface: int ``[M]`` surface ids.
        uv: float ``[M, 2]`` surface coordinates in metres.
        footprint: float ``[M]`` size of a pixel on the surface in metres (selects the mip
            level); None samples the full-resolution level.

    Returns:
        float32 ``[M, 3]`` albedo in [0, 1].
    """
    n = maps.size
    s = maps.texels_per_metre[surface]
    c, si = maps.cos_sin[surface, 0], maps.cos_sin[surface, 1]
    u = uv[:, 0].astype(np.float32)
    v = uv[:, 1].astype(np.float32)
    x = (c * u - si * v) * s + maps.offset[surface, 0]
    y = (si * u + c * v) * s + maps.offset[surface, 1]
    if maps.tiling == "mirrored":
        x, y = _mirror(x, n), _mirror(y, n)
    else:
        x, y = _cells(x, y, surface, n)
    image = maps.image_of[surface]
    if footprint is None:
        return _bilinear(maps.levels[0], image, x, y) * np.float32(1.0 / 255.0)
    lod = np.log2(np.maximum(footprint * s, 1.0)).astype(np.float32)
    lod = np.minimum(lod, len(maps.levels) - 1.0)
    lo = np.floor(lod).astype(np.int64)
    frac = (lod - lo)[:, None]
    out = np.zeros((surface.size, 3), np.float32)
    for level_index in np.unique(lo):
        sel = np.nonzero(lo == level_index)[0]
        colour = None
        for k, weight in ((level_index, 1.0 - frac[sel]), (level_index + 1, frac[sel])):
            if k >= len(maps.levels):
                continue
            scale = np.float32(2.0**-k)
            xs = (x[sel] + 0.5) * scale - 0.5
            ys = (y[sel] + 0.5) * scale - 0.5
            term = _bilinear(maps.levels[k], image[sel], xs, ys) * weight
            colour = term if colour is None else colour + term
        out[sel] = colour
    return out * np.float32(1.0 / 255.0)
