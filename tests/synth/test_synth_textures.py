"""Surface textures do not repeat themselves (no symmetry an SfM mapper could take for a
second registration), and stay continuous inside a cell."""

from __future__ import annotations

import numpy as np

from merg3r_flow.synth.textures import SurfaceMaps, make_texture, mip_pyramid, sample_surfaces


def _maps(size: int = 64) -> SurfaceMaps:
    texture = make_texture(np.random.default_rng(5), size)[None]
    return SurfaceMaps(
        levels=mip_pyramid(texture),
        image_of=np.zeros(2, np.int64),
        texels_per_metre=np.ones(2, np.float32),
        cos_sin=np.tile(np.array([[1.0, 0.0]], np.float32), (2, 1)),
        offset=np.zeros((2, 2), np.float32),
    )


def _albedo(maps: SurfaceMaps, uv: np.ndarray, surface: int = 0) -> np.ndarray:
    return sample_surfaces(maps, np.full(len(uv), surface, np.int64), uv.astype(np.float32))


def test_a_surface_has_no_point_mirror_or_translation_symmetry() -> None:
    """Around a corner of the texture period (where mirrored repetition had a centre of
    180-degree symmetry), the albedo at c + d differs from that at c - d (and at the mirror
    images and one period on): the texture does not repeat over a large surface."""
    maps = _maps()
    period = maps.size - 1
    d = np.random.default_rng(0).uniform(1.0, period / 2.0, size=(400, 2))
    for corner in (np.array([period, period]), np.array([3 * period, 2 * period])):
        here = _albedo(maps, corner + d)
        for other in (
            corner - d,
            corner + d * [-1, 1],
            corner + d * [1, -1],
            corner + d + [period, 0],
        ):
            assert np.abs(here - _albedo(maps, other)).mean() > 0.03


def test_the_texture_is_continuous_inside_a_cell_and_differs_between_surfaces() -> None:
    maps = _maps()
    period = maps.size - 1
    u = np.linspace(period + 3.0, 2 * period - 3.0, 200)
    uv = np.stack([u, np.full_like(u, period + 10.0)], axis=1)
    a = _albedo(maps, uv)
    # neighbouring samples a fraction of a texel apart are close (bilinear, no seam here) ...
    steps = np.abs(np.diff(a, axis=0)).max(axis=1)
    assert np.quantile(steps, 0.9) < 0.15
    # ... the same call is deterministic, and another surface on the same image reads elsewhere
    assert np.array_equal(a, _albedo(maps, uv))
    assert np.abs(a - _albedo(maps, uv, surface=1)).mean() > 0.03
