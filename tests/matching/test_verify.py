"""Geometric verification with aligned cameras, depth lookup and the epipolar fallback."""

from __future__ import annotations

import numpy as np

from merg3r_flow.backends.base import resize_crop_affine
from merg3r_flow.features import FeatureOptions, make_extractor
from merg3r_flow.matching.matchers import make_matcher
from merg3r_flow.matching.verify import (
    METHOD_BIDIRECTIONAL,
    METHOD_EPIPOLAR,
    METHOD_ONE_WAY,
    DepthView,
    VerifyOptions,
    fundamental_matrix,
    lift,
    project,
    sample_depth,
    sample_grid,
    verify_matches,
    verify_with_depth_views,
)
from tests.matching.scene import render_views, true_error


def test_sample_grid_through_affine() -> None:
    """A half-resolution map of a linear function is read back exactly at original pixels."""
    A = resize_crop_affine(0.5, 0.5)
    h, w = 30, 40
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    # original x = (u + 0.5) / 0.5 - 0.5 = 2u + 0.5: store 1 + x + 2 y at prediction pixels
    grid = 1.0 + (2 * u + 0.5) + 2.0 * (2 * v + 0.5)
    xy = np.array([[10.0, 7.0], [33.3, 21.9], [50.0, 40.0]])
    np.testing.assert_allclose(sample_grid(grid, A, xy, "bilinear"), 1 + xy[:, 0] + 2 * xy[:, 1])
    near = sample_grid(grid, A, xy, "nearest")
    assert np.all(np.abs(near - (1 + xy[:, 0] + 2 * xy[:, 1])) <= 3.0 + 1e-9)
    assert sample_grid(grid, A, np.array([[-5.0, 3.0], [200.0, 3.0]]), "bilinear").tolist() == [
        0.0,
        0.0,
    ]
    holes = grid.copy()
    holes[5, 5] = 0.0  # a hole: bilinear next to it falls back to the nearest pixel (the hole)
    out = sample_grid(holes, A, np.array([[11.0, 11.0], [13.0, 13.0]]), "bilinear")
    assert out[0] == 0.0 and out[1] == 1 + 13 + 26


def test_lift_project_round_trip() -> None:
    views = render_views([0], total=40)
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [159, 119], size=(20, 2))
    z = rng.uniform(1, 5, 20)
    uv, zz = project(lift(xy, z, views.cams[0], views.K), views.cams[0], views.K)
    np.testing.assert_allclose(uv, xy, atol=1e-9)
    np.testing.assert_allclose(zz, z, atol=1e-9)


def _matches_with_outliers(seed: int = 0):
    views = render_views([0, 2], total=40)
    ex = make_extractor(FeatureOptions(name="sift", max_keypoints=1024))
    f0, f1 = (ex.extract(im) for im in views.images)
    m = make_matcher("sift").match(f0, f1)
    idx = m.indices.copy()
    rng = np.random.default_rng(seed)
    n_bad = int(0.3 * len(idx) / 0.7)  # 30 % of all matches are random wrong ones
    bad = np.stack([rng.integers(0, len(f0), n_bad), rng.integers(0, len(f1), n_bad)], 1)
    idx = np.concatenate([idx, bad])
    return views, f0.keypoints[idx[:, 0]], f1.keypoints[idx[:, 1]]


def test_verification_raises_precision_with_scaled_subset_depth() -> None:
    """Depth in subset units (world / s) with depth_scale = s, at half prediction resolution."""
    views, xy0, xy1 = _matches_with_outliers()
    s = 2.5
    pred = [views.depth[i][::2, ::2] / s for i in (0, 1)]  # pixel (u, v) <- original (2u, 2v)
    # with an exact half-resolution sampling the affine is x_p = x_o / 2 (no centre shift)
    A = np.array([[0.5, 0, 0], [0, 0.5, 0]])
    v0, v1 = (DepthView(p, A, depth_scale=s) for p in pred)
    res = verify_with_depth_views(
        xy0,
        xy1,
        views.cams[0],
        views.K,
        views.cams[1],
        views.K,
        v0,
        v1,
        VerifyOptions(threshold_px=4.0),
    )
    truth = true_error(xy0, xy1, views, 0, 1) < 4.0
    raw_precision = truth.mean()
    ver_precision = truth[res.mask].mean()
    recall = (res.mask & truth).sum() / truth.sum()
    assert res.raw == len(xy0) and res.verified == int(res.mask.sum())
    assert raw_precision < 0.75
    assert ver_precision > 0.95 and ver_precision - raw_precision > 0.25
    assert recall > 0.8
    assert np.all(res.method[res.mask] >= METHOD_ONE_WAY)


def test_wrong_depth_scale_rejects_good_matches() -> None:
    """Forgetting the subset scale breaks the check (guards the depth_scale plumbing)."""
    views, xy0, xy1 = _matches_with_outliers()
    s = 2.5
    A = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    good = DepthView(views.depth[0] / s, A, depth_scale=s)
    wrong = DepthView(views.depth[0] / s, A, depth_scale=1.0)
    cams = (views.cams[0], views.K, views.cams[1], views.K)
    ok = verify_with_depth_views(xy0, xy1, *cams, good, None).verified
    bad = verify_with_depth_views(xy0, xy1, *cams, wrong, None).verified
    assert bad < 0.5 * ok


def test_epipolar_fallback_without_depth() -> None:
    views, xy0, xy1 = _matches_with_outliers(seed=1)
    res = verify_matches(
        xy0,
        xy1,
        views.cams[0],
        views.K,
        views.cams[1],
        views.K,
        None,
        None,
        VerifyOptions(threshold_px=2.0),
    )
    assert np.all(res.method == METHOD_EPIPOLAR)
    truth = true_error(xy0, xy1, views, 0, 1) < 4.0
    assert truth[res.mask].mean() > 0.85 > truth.mean()
    assert (res.mask & truth).sum() / truth.sum() > 0.8
    off = verify_matches(
        xy0,
        xy1,
        views.cams[0],
        views.K,
        views.cams[1],
        views.K,
        None,
        None,
        VerifyOptions(epipolar_fallback=False),
    )
    assert off.verified == 0


def test_fundamental_matrix_and_mixed_methods() -> None:
    """GT correspondences satisfy F exactly; per-match method follows depth availability."""
    views = render_views([0, 1], total=40)
    rng = np.random.default_rng(2)
    xy0 = rng.uniform([10, 10], [150, 110], size=(30, 2))
    ident = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    z0 = sample_depth(DepthView(views.depth[0], ident), xy0)
    uv, _ = project(lift(xy0, z0, views.cams[0], views.K), views.cams[1], views.K)
    F = fundamental_matrix(views.cams[0], views.K, views.cams[1], views.K)
    h0 = np.c_[xy0, np.ones(30)]
    h1 = np.c_[uv, np.ones(30)]
    line = h0 @ F.T
    dist = np.abs(np.sum(h1 * line, 1)) / np.linalg.norm(line[:, :2], axis=1)
    assert dist.max() < 1e-6
    z1 = np.zeros(30)
    z0m = z0.copy()
    z0m[:10] = 0.0
    res = verify_matches(xy0, uv, views.cams[0], views.K, views.cams[1], views.K, z0m, z1)
    assert np.all(res.method[:10] == METHOD_EPIPOLAR)
    assert np.all(res.method[10:] == METHOD_ONE_WAY)
    assert res.mask.all()
    z1_true = project(lift(xy0, z0, views.cams[0], views.K), views.cams[1], views.K)[1]
    res2 = verify_matches(xy0, uv, views.cams[0], views.K, views.cams[1], views.K, z0, z1_true)
    assert np.all(res2.method == METHOD_BIDIRECTIONAL) and res2.error.max() < 1e-6


def test_real_matches_agree_with_reference_cameras(shared_data) -> None:
    """fountain_p11: SIFT matches of neighbouring views satisfy the survey cameras' epipolar
    geometry (checks keypoint scaling and pixel-centre conventions at original resolution)."""
    from merg3r_flow.imageio import load_rgb
    from merg3r_flow.io.reference import load_reference

    root = shared_data / "fountain_p11"
    cams = load_reference(root).cameras
    names = sorted(cams.names)[:2]
    sel = cams.select(names)
    ex = make_extractor(FeatureOptions(name="sift", max_keypoints=2048, resize_max_side=512))
    f0, f1 = (ex.extract(load_rgb(root / "images" / n)) for n in names)
    m = make_matcher("sift").match(f0, f1)
    xy0, xy1 = f0.keypoints[m.indices[:, 0]], f1.keypoints[m.indices[:, 1]]
    res = verify_matches(xy0, xy1, sel.cam_from_world[0], sel.K[0], sel.cam_from_world[1], sel.K[1])
    assert res.raw > 100
    assert res.verified / res.raw > 0.7
    assert np.median(res.error) < 2.0
