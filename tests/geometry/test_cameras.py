"""The camera kernel: COLMAP camera <-> (K, distortion) per model, and the OpenCV <-> COLMAP
pixel-centre shift (known answers, round trips, pycolmap's own projection)."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.geometry.cameras import (
    COLMAP_CAMERA_PARAMS,
    COLMAP_MODELS,
    COLMAP_PIXEL_SHIFT,
    K_from_colmap_camera,
    K_from_colmap_params,
    colmap_from_opencv_K,
    colmap_from_opencv_pixels,
    colmap_params_from_K,
    opencv_from_colmap_K,
    opencv_from_colmap_pixels,
)


def random_params(model: str, rng: np.random.Generator) -> np.ndarray:
    f = rng.uniform(300.0, 1500.0)
    values = {
        "f": f,
        "fx": f,
        "fy": f * rng.uniform(0.9, 1.1),
        "cx": rng.uniform(200.0, 450.0),
        "cy": rng.uniform(150.0, 330.0),
        "k1": rng.normal(0.0, 0.05),
        "k2": rng.normal(0.0, 0.02),
        "p1": rng.normal(0.0, 0.002),
        "p2": rng.normal(0.0, 0.002),
    }
    return np.array([values[name] for name in COLMAP_CAMERA_PARAMS[model]])


def opencv_project(x_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """[P, 2] pixels of camera points [P, 3] with OpenCV's (k1, k2, p1, p2) model."""
    x, y = x_cam[:, 0] / x_cam[:, 2], x_cam[:, 1] / x_cam[:, 2]
    k1, k2, p1, p2 = dist
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)


def test_shift_known_answers_and_dtypes() -> None:
    assert COLMAP_PIXEL_SHIFT == 0.5
    # the centre of the top-left pixel: (0, 0) in OpenCV, (0.5, 0.5) in COLMAP
    np.testing.assert_array_equal(colmap_from_opencv_pixels([0.0, 0.0]), [0.5, 0.5])
    np.testing.assert_array_equal(opencv_from_colmap_pixels([[0.5, 0.5], [10.0, 3.0]]),
                                  [[0.0, 0.0], [9.5, 2.5]])  # fmt: skip
    kp = np.array([[1.25, 2.0]], np.float32)
    assert colmap_from_opencv_pixels(kp).dtype == np.float32
    assert opencv_from_colmap_pixels(kp).dtype == np.float32
    assert colmap_from_opencv_pixels(np.array([[3, 4]])).dtype == np.float64
    assert kp[0, 0] == np.float32(1.25)  # the input is not modified
    K = np.array([[100.0, 0.0, 49.5], [0.0, 110.0, 39.5], [0.0, 0.0, 1.0]])
    K_colmap = colmap_from_opencv_K(K)
    np.testing.assert_array_equal(
        K_colmap, [[100.0, 0.0, 50.0], [0.0, 110.0, 40.0], [0.0, 0.0, 1.0]]
    )
    np.testing.assert_array_equal(opencv_from_colmap_K(K_colmap), K)
    assert K[0, 2] == 49.5  # a copy, not in place
    Ks = np.stack([K, 2 * K])
    Ks[1, 2] = [0, 0, 1]
    np.testing.assert_array_equal(colmap_from_opencv_K(Ks)[:, :2, 2], Ks[:, :2, 2] + 0.5)


def test_pinhole_known_answer() -> None:
    K, dist = K_from_colmap_params("PINHOLE", [100.0, 110.0, 50.0, 40.0])
    np.testing.assert_array_equal(K, [[100.0, 0.0, 49.5], [0.0, 110.0, 39.5], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(dist, np.zeros(4))
    K, dist = K_from_colmap_params("SIMPLE_RADIAL", [100.0, 50.0, 40.0, 0.01])
    np.testing.assert_array_equal(K, [[100.0, 0.0, 49.5], [0.0, 100.0, 39.5], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(dist, [0.01, 0.0, 0.0, 0.0])
    # a 2x larger image: scaled in COLMAP centres (50 -> 100), then shifted
    K, _ = K_from_colmap_params("PINHOLE", [100.0, 110.0, 50.0, 40.0], scale=2.0)
    np.testing.assert_array_equal(K, [[200.0, 0.0, 99.5], [0.0, 220.0, 79.5], [0.0, 0.0, 1.0]])
    assert colmap_params_from_K("PINHOLE", [[100, 0, 49.5], [0, 110, 39.5], [0, 0, 1]]) == (
        100.0, 110.0, 50.0, 40.0,
    )  # fmt: skip
    # single-focal models take the mean focal length
    assert colmap_params_from_K("SIMPLE_PINHOLE", [[100, 0, 9.5], [0, 102, 4.5], [0, 0, 1]]) == (
        101.0, 10.0, 5.0,
    )  # fmt: skip


@pytest.mark.parametrize("model", COLMAP_MODELS)
def test_round_trips_per_model(model: str) -> None:
    rng = np.random.default_rng(sum(map(ord, model)))
    for _ in range(20):
        params = random_params(model, rng)
        K, dist = K_from_colmap_params(model, params)
        assert K.shape == (3, 3) and dist.shape == (4,)
        np.testing.assert_array_equal(K[2], [0.0, 0.0, 1.0])
        centre = [1, 2] if COLMAP_CAMERA_PARAMS[model][0] == "f" else [2, 3]
        np.testing.assert_array_equal(K[:2, 2], params[centre] - 0.5)
        back = colmap_params_from_K(model, K, dist)
        assert all(type(v) is float for v in back)
        np.testing.assert_array_equal(back, params)  # bit for bit
        K2, dist2 = K_from_colmap_params(model, back)
        np.testing.assert_array_equal(K2, K)
        np.testing.assert_array_equal(dist2, dist)


@pytest.mark.parametrize("model", COLMAP_MODELS)
def test_pycolmap_projection_is_opencv_plus_half_pixel(model: str) -> None:
    """A point projected by the COLMAP camera is the OpenCV projection with K and distortion
    from the kernel, plus exactly 0.5 on both axes."""
    import pycolmap

    rng = np.random.default_rng(7 + len(model))
    params = random_params(model, rng)
    camera = pycolmap.Camera(model=model, width=640, height=480, params=params)
    K, dist = K_from_colmap_camera(camera)
    K_p, dist_p = K_from_colmap_params(model, params)
    np.testing.assert_array_equal(K, K_p)
    np.testing.assert_array_equal(dist, dist_p)
    x_cam = np.column_stack([rng.uniform(-0.4, 0.4, (50, 2)), rng.uniform(1.0, 5.0, 50)])
    theirs = np.asarray(camera.img_from_cam(x_cam), np.float64)
    ours = opencv_project(x_cam, K, dist)
    np.testing.assert_allclose(theirs - ours, 0.5, rtol=0, atol=1e-9)
    # and back: COLMAP's unprojection of our pixels shifted to its centres
    rays = np.asarray(camera.cam_from_img(colmap_from_opencv_pixels(ours)), np.float64)
    np.testing.assert_allclose(rays[:, :2], x_cam[:, :2] / x_cam[:, 2:], atol=1e-7)


def test_scale_matches_a_rescaled_pycolmap_camera() -> None:
    import pycolmap

    camera = pycolmap.Camera(model="PINHOLE", width=320, height=240,
                             params=[300.0, 310.0, 161.0, 118.0])  # fmt: skip
    K, _ = K_from_colmap_camera(camera, scale=2.0)
    big = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=camera.params)
    big.rescale(640, 480)
    np.testing.assert_allclose(K, K_from_colmap_camera(big)[0], rtol=0, atol=1e-12)


def test_refusals() -> None:
    with pytest.raises(ValueError, match="FULL_OPENCV"):
        K_from_colmap_params("FULL_OPENCV", np.zeros(12))
    with pytest.raises(ValueError, match="params"):
        K_from_colmap_params("PINHOLE", [1.0, 2.0, 3.0])
    K = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="cannot hold"):
        colmap_params_from_K("PINHOLE", K, [0.1, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="cannot hold"):
        colmap_params_from_K("SIMPLE_RADIAL", K, [0.1, 0.01, 0.0, 0.0])
    with pytest.raises(ValueError, match="not one of"):
        colmap_params_from_K("EQUIRECTANGULAR", K)
