"""Sim(3) from shared cameras, and the decision rule."""

from __future__ import annotations

import numpy as np

from merg3r_flow.align.correspondences import Correspondences
from merg3r_flow.align.fallback import DecisionOptions, choose, sim3_from_cameras
from merg3r_flow.align.irls import irls_sim3
from merg3r_flow.geometry.rotations import relative_rotation_angle, rotation_about_axis
from merg3r_flow.geometry.sim3 import apply_sim3, invert_sim3, transform_poses
from tests.align.scene import orbit_cameras, random_sim3


def _cams(rng: np.random.Generator, n: int):
    world = orbit_cameras(n, rng)
    a_w, b_w = random_sim3(rng), random_sim3(rng)
    from merg3r_flow.geometry.sim3 import compose_sim3

    return (
        transform_poses(world, a_w),
        transform_poses(world, b_w),
        compose_sim3(a_w, invert_sim3(b_w)),
    )


def test_cameras_recover_the_transform_exactly() -> None:
    rng = np.random.default_rng(0)
    Pa, Pb, true = _cams(rng, 5)
    s, R, t = sim3_from_cameras(Pa, Pb)
    assert abs(s / true[0] - 1) < 1e-12
    assert relative_rotation_angle(R, true[1]) < 1e-9
    assert np.allclose(t, true[2], atol=1e-9)


def test_one_bad_camera_of_five_is_tolerated() -> None:
    rng = np.random.default_rng(1)
    Pa, Pb, true = _cams(rng, 5)
    Pb[2, :, :3] = rotation_about_axis([1, 0, 0], 0.05) @ Pb[2, :, :3]
    Pb[2, :, 3] += 0.5
    s, R, _ = sim3_from_cameras(Pa, Pb)
    assert abs(s / true[0] - 1) < 0.05
    assert np.degrees(relative_rotation_angle(R, true[1])) < 1.0


def test_single_or_coincident_cameras() -> None:
    rng = np.random.default_rng(2)
    Pa, Pb, true = _cams(rng, 2)
    assert sim3_from_cameras(Pa[:1], Pb[:1]) is None
    s, _, t = sim3_from_cameras(Pa[:1], Pb[:1], depth_ratio=true[0])
    assert abs(s / true[0] - 1) < 1e-12 and np.allclose(t, true[2], atol=1e-9)
    same = np.repeat(Pa[:1], 3, axis=0)
    assert sim3_from_cameras(same, np.repeat(Pb[:1], 3, axis=0)) is None
    assert sim3_from_cameras(np.zeros((0, 3, 4)), np.zeros((0, 3, 4))) is None
    nan = Pa.copy()
    nan[0] = np.nan
    assert sim3_from_cameras(nan, Pb) is None  # one finite camera left, no depth ratio


def _corr(points_a, points_b, Pa, Pb) -> Correspondences:
    n = len(points_a)
    return Correspondences(
        0, 1, points_a, points_b, np.ones(n), np.ones(n), np.ones(n), np.zeros(n, np.int64),
        np.arange(len(Pa)), Pa, Pb, n, n, None, None, None,
    )  # fmt: skip


def test_choose_dense_then_fallbacks_never_nan() -> None:
    rng = np.random.default_rng(3)
    Pa, Pb, true = _cams(rng, 4)
    pb = rng.normal(size=(300, 3))
    pa = apply_sim3(true, pb)
    corr = _corr(pa, pb, Pa, Pb)
    fit = irls_sim3(pb, pa)
    d = choose(fit, corr)
    assert d.method == "dense" and d.reason == ""
    # inconsistent points: the fit's inlier fraction is too small -> cameras
    pa_bad = pa + rng.normal(size=pa.shape) * 5 * true[0]
    bad = _corr(pa_bad, pb, Pa, Pb)
    d = choose(irls_sim3(pb, pa_bad), bad, DecisionOptions(min_inliers=0.5))
    assert d.method == "cameras" and "inlier fraction" in d.reason
    assert abs(d.sim3[0] / true[0] - 1) < 1e-9
    # collinear points: no dense fit, cameras
    d = choose(None, corr, fit_error="points are collinear")
    assert d.method == "cameras" and "collinear" in d.reason
    # too few and one camera only: failed, no transform
    few = _corr(pa[:5], pb[:5], Pa[:1], Pb[:1])
    d = choose(None, few)
    assert d.method == "failed" and d.sim3 is None and "only 5 depth correspondences" in d.reason
