"""Screen-space culling of the ray cast gives exactly the hits of the unculled cast."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.synth.dataset import cached_scene
from merg3r_flow.synth.render import camera_rays, cast, ray_pixels
from merg3r_flow.synth.scenes import SCENE_NAMES
from merg3r_flow.synth.trajectories import make_trajectory

W, H = 160, 120


def _K() -> np.ndarray:
    f = (W / 2) / np.tan(np.deg2rad(60.0) / 2)
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_culled_cast_equals_full_cast(name: str) -> None:
    scene = cached_scene(name, 3, 32)
    rng = np.random.default_rng(5)
    cams = np.concatenate(
        [
            make_trajectory(scene, scene.natural_trajectory, 10, rng)[::3],
            make_trajectory(scene, "random", 3, rng),
        ]
    )
    K = _K()
    for cam in cams:
        origin, D = camera_rays(cam, K, W, H, (0.0, 0.0))
        # grid rays (sorted rows) and jittered rays in random order (the sorting path)
        _, Dj = camera_rays(cam, K, W, H, (0.37, -0.41))
        Dj = Dj[rng.permutation(Dj.shape[0])]
        for rays in (D, Dj):
            full = cast(scene, origin, rays)
            culled = cast(scene, origin, rays, (cam, K))
            assert (full[1] > 0).mean() > 0.2
            for a, b in zip(full, culled, strict=True):
                np.testing.assert_array_equal(a, b)
        u, v = ray_pixels(cam, K, D)
        np.testing.assert_allclose(u, np.tile(np.arange(W), H), atol=1e-3)
        np.testing.assert_allclose(v, np.repeat(np.arange(H), W), atol=1e-3)
