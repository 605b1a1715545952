"""Lifting depth with refined cameras, and the streamed dense builder."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from merg3r_flow.errors import InputError
from merg3r_flow.export.dense import (
    DenseOptions,
    FrameCamera,
    build_dense,
    iter_frames,
    lift_depth,
    sample_spacing,
    undistort_simple_radial,
)
from merg3r_flow.export.inputs import RefinedCameras
from merg3r_flow.export.voxel import VoxelAccumulator
from merg3r_flow.matching.verify import DepthView
from tests.export.scene import project


def _camera(rng: np.random.Generator, k1: float = 0.0) -> FrameCamera:
    R = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
    pose = np.concatenate([R, rng.normal(size=(3, 1))], axis=1)
    K = np.array([[180.0, 0.0, 99.2], [0.0, 170.0, 74.6], [0.0, 0.0, 1.0]])
    return FrameCamera(cam_from_world=pose, K=K, k1=k1, width=200, height=150)


def _view(rng: np.random.Generator, h: int = 64, w: int = 90) -> DepthView:
    depth = rng.uniform(1.0, 4.0, size=(h, w)).astype(np.float32)
    conf = rng.uniform(0.0, 1.0, size=(h, w)).astype(np.float32)
    depth[3, :10] = 0.0
    depth[5, 5] = np.nan
    conf[7, :20] = 0.0
    # prediction pixels = 0.4 * original + offset; the grid reaches past the image (padding)
    affine = np.array([[0.4, 0.0, 0.3], [0.0, 0.4, -0.13]])
    return DepthView(depth=depth, pred_from_orig=affine, depth_scale=2.5, confidence=conf)


def test_undistort_inverts_simple_radial_distortion() -> None:
    rng = np.random.default_rng(0)
    xu = rng.uniform(-0.6, 0.6, size=(500, 2))
    for k1 in (-0.2, 0.0, 0.05, 0.3):
        xd = xu * (1.0 + k1 * np.sum(xu * xu, axis=1, keepdims=True))
        np.testing.assert_allclose(undistort_simple_radial(xd, k1), xu, atol=1e-9)


@pytest.mark.parametrize(("k1", "stride"), [(0.0, 1), (0.08, 1), (-0.05, 3)])
def test_lifted_points_reproject_to_their_pixels_at_their_depth(k1: float, stride: int) -> None:
    rng = np.random.default_rng(1)
    camera, view = _camera(rng, k1), _view(rng)
    xyz, xy, conf = lift_depth(view, camera, stride, confidence_percentile=70, min_confidence=0.2)

    # the expected selection, computed independently
    d = view.depth[::stride, ::stride]
    c = view.confidence[::stride, ::stride]
    vs, us = np.mgrid[0 : view.depth.shape[0] : stride, 0 : view.depth.shape[1] : stride]
    valid = np.isfinite(d) & (d > 0) & (c > 0)
    keep = valid & (c >= max(0.2, np.percentile(c[valid], 70)))
    orig = (np.stack([us[keep], vs[keep]], axis=1) - [0.3, -0.13]) / 0.4
    inside = (orig[:, 0] >= -0.5) & (orig[:, 0] < 199.5) & (orig[:, 1] >= -0.5)
    inside &= orig[:, 1] < 149.5
    assert 0 < inside.sum() < keep.sum()  # the padding is cut away
    np.testing.assert_allclose(xy, orig[inside], atol=1e-9)
    np.testing.assert_array_equal(conf, c[keep][inside])
    assert xyz.shape == (int(inside.sum()), 3) and conf.dtype == np.float32

    pose = camera.cam_from_world
    z = (xyz @ pose[:, :3].T + pose[:, 3])[:, 2]
    np.testing.assert_allclose(z, d[keep][inside].astype(np.float64) * 2.5, rtol=1e-9)
    np.testing.assert_allclose(project(xyz, pose, camera.K, k1), xy, atol=1e-6)


def test_lift_without_confidence_keeps_every_valid_pixel() -> None:
    rng = np.random.default_rng(2)
    view = _view(rng)
    affine = np.array([[0.4, 0.0, 0.0], [0.0, 0.4, 0.0]])  # every pixel inside the image
    view = DepthView(view.depth, affine, view.depth_scale, confidence=None)
    camera = FrameCamera(np.eye(3, 4), np.diag([80.0, 80.0, 1.0]), 0.0, 400, 400)
    xyz, _xy, conf = lift_depth(view, camera, 1, confidence_percentile=50)
    good = np.isfinite(view.depth) & (view.depth > 0)
    assert len(xyz) == good.sum() and np.all(conf == 1.0)


def _cameras(n: int, rng: np.random.Generator) -> RefinedCameras:
    cams = [_camera(rng) for _ in range(n)]
    return RefinedCameras(
        image_ids=np.arange(10, 10 + n, dtype=np.int64),
        cam_from_world=np.stack([c.cam_from_world for c in cams]),
        K=np.stack([c.K for c in cams]),
        k1=np.zeros(n),
        model=("PINHOLE",) * n,
        camera_id=np.arange(n),
        width=np.full(n, 200),
        height=np.full(n, 150),
        unregistered=0,
    )


def test_dense_builder_streams_one_frame_at_a_time_within_the_budget() -> None:
    rng = np.random.default_rng(3)
    n = 40
    cameras = _cameras(n, rng)
    views = {int(i): _view(np.random.default_rng(int(i))) for i in cameras.image_ids}
    views[12] = None  # a frame without depth
    options = DenseOptions(confidence_percentile=None, max_points=400)
    acc = VoxelAccumulator(0.002, max_points=400, flush_points=2000)
    seen: list[int] = []
    lifted_before: list[int] = []

    def depth_of(image_id: int):
        # frame k is lifted only after every earlier frame went into the accumulator
        seen.append(image_id)
        lifted_before.append(acc.points_in)
        return views[image_id]

    image = np.zeros((150, 200, 3), np.uint8)
    image[..., 0] = 200
    sizes: list[int] = []
    rows: list[int] = []

    def frames():
        for frame in iter_frames(cameras, depth_of, lambda _i: image, options):
            sizes.append(len(frame))
            yield frame
            rows.append(acc.stored_rows)

    result = build_dense(frames(), acc)
    assert seen == cameras.image_ids.tolist()
    assert lifted_before == [0, *np.cumsum(sizes)[:-1].tolist()]
    assert result.frames == n - 1 and result.frames_without_depth == 1
    assert result.points_in == sum(sizes) > 40 * 400
    assert max(rows) <= 400 + 2000 + max(sizes) and result.peak_rows == max(rows)
    assert len(result.cloud) <= 400 and result.coarsenings > 0
    assert np.all(result.cloud.rgb == [200, 0, 0])


def test_colours_are_sampled_at_the_original_pixels() -> None:
    rng = np.random.default_rng(4)
    cameras = _cameras(1, rng)
    view = _view(rng)
    image = np.zeros((150, 200, 3), np.uint8)
    image[..., 0] = np.arange(200)[None, :]  # red = column, green = row
    image[..., 1] = np.arange(150)[:, None]
    frame = next(iter_frames(cameras, lambda _i: view, lambda _i: image, DenseOptions()))
    camera = FrameCamera(cameras.cam_from_world[0], cameras.K[0], 0.0, 200, 150)
    xy = project(frame.xyz, camera.cam_from_world, camera.K, 0.0)
    assert np.array_equal(frame.rgb[:, 0], np.clip(np.rint(xy[:, 0]), 0, 199).astype(np.uint8))
    assert np.array_equal(frame.rgb[:, 1], np.clip(np.rint(xy[:, 1]), 0, 149).astype(np.uint8))
    assert np.all(frame.rgb[:, 2] == 0)


def test_an_image_of_the_wrong_size_is_an_input_error() -> None:
    rng = np.random.default_rng(5)
    cameras = _cameras(2, rng)
    view = _view(rng)
    small = np.zeros((100, 120, 3), np.uint8)
    with pytest.raises(InputError, match="120x100 but its camera is 200x150"):
        list(iter_frames(cameras, lambda _i: view, lambda _i: small, DenseOptions()))


def test_sample_spacing_is_depth_over_focal_in_depth_pixels() -> None:
    rng = np.random.default_rng(6)
    cameras = _cameras(3, rng)
    depth = np.full((60, 80), 2.0, np.float32)
    view = DepthView(depth, np.array([[0.5, 0, 0], [0, 0.5, 0]]), 3.0, np.ones_like(depth))
    f = np.sqrt(180.0 * 170.0)
    assert sample_spacing(cameras, lambda _i: view, stride=2) == pytest.approx(
        2.0 * 3.0 * 2 / (f * 0.5)
    )
    assert sample_spacing(cameras, lambda _i: None) is None
