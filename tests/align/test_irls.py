"""Robust Sim(3) fitting: exact, outliers, heavy tails, degeneracy, convergence."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.align.irls import (
    DegenerateAlignmentError,
    IrlsOptions,
    degeneracy,
    irls_sim3,
)
from merg3r_flow.geometry.rotations import relative_rotation_angle
from merg3r_flow.geometry.sim3 import apply_sim3, umeyama
from tests.align.scene import random_sim3


def _errors(fit_sim, true_sim) -> tuple[float, float, float]:
    s, R, t = fit_sim
    s0, R0, t0 = true_sim
    rot = float(np.degrees(relative_rotation_angle(R, R0)))
    return rot, abs(s / s0 - 1.0), float(np.linalg.norm(t - t0))


def test_exact_correspondences_recover_sim3_to_1e9() -> None:
    rng = np.random.default_rng(0)
    true = random_sim3(rng)
    src = rng.normal(size=(500, 3)) * [3.0, 1.0, 2.0]
    dst = apply_sim3(true, src)
    fit = irls_sim3(src, dst, rng.uniform(0.1, 1.0, 500))
    rot, scale_err, t_err = _errors(fit.sim3, true)
    assert np.radians(rot) < 1e-9 and scale_err < 1e-9 and t_err < 1e-9
    assert fit.converged and fit.inlier_fraction == 1.0
    assert fit.median_residual < 1e-9


def test_thirty_percent_gross_outliers_are_survived() -> None:
    rng = np.random.default_rng(1)
    true = random_sim3(rng)
    n = 2000
    src = rng.uniform(-2, 2, size=(n, 3))
    dst = apply_sim3(true, src) + rng.normal(scale=1e-3 * true[0], size=(n, 3))
    bad = rng.choice(n, int(0.3 * n), replace=False)
    # gross outliers: shifted far in one common direction (a biased, not random, corruption)
    dst[bad] += rng.uniform(1.0, 5.0, size=(len(bad), 1)) * true[0] * np.array([1.0, 0.5, 0.0])
    fit = irls_sim3(src, dst)
    rot, scale_err, _ = _errors(fit.sim3, true)
    assert rot < 0.1
    assert scale_err < 1e-3
    assert 0.6 < fit.inlier_fraction < 0.8
    plain = umeyama(src, dst)
    assert _errors(plain, true)[0] > 0.3  # the outliers do break plain least squares


def test_heavy_tailed_noise_beats_plain_umeyama() -> None:
    rng = np.random.default_rng(2)
    wins = 0
    for trial in range(5):
        true = random_sim3(rng)
        n = 1500
        src = rng.uniform(-1, 1, size=(n, 3))
        noise = rng.standard_t(df=1.5, size=(n, 3)) * 0.01 * true[0]
        dst = apply_sim3(true, src) + noise
        fit = irls_sim3(src, dst, options=IrlsOptions(seed=trial))
        e_irls = _errors(fit.sim3, true)
        e_plain = _errors(umeyama(src, dst), true)
        wins += int(e_irls[0] < e_plain[0] and e_irls[1] < e_plain[1])
        assert e_irls[0] < 0.2
    assert wins >= 4


def test_iterates_to_convergence_past_five_iterations_and_stops() -> None:
    rng = np.random.default_rng(3)
    true = random_sim3(rng)
    n = 1000
    src = rng.uniform(-1, 1, size=(n, 3))
    dst = apply_sim3(true, src) + rng.standard_t(df=2.0, size=(n, 3)) * 0.02 * true[0]
    opts = IrlsOptions(robust_init=False, max_iter=200, tol=1e-12)
    fit = irls_sim3(src, dst, options=opts)
    assert fit.converged
    assert 5 < fit.iterations < 200
    # a fixed 5 iterations leaves a transform measurably away from the converged one
    five = irls_sim3(src, dst, options=opts.model_copy(update={"max_iter": 5}))
    assert not five.converged
    assert five.cost >= fit.cost


def test_huber_threshold_follows_the_destination_scale() -> None:
    rng = np.random.default_rng(4)
    src = rng.uniform(-1, 1, size=(300, 3))
    fits = [irls_sim3(src, k * src) for k in (0.01, 100.0)]
    assert fits[1].huber_delta / fits[0].huber_delta == pytest.approx(1e4, rel=1e-6)
    assert irls_sim3(src, src, scale=7.0).huber_delta == pytest.approx(0.02 * 7.0)


@pytest.mark.parametrize(
    ("src", "reason"),
    [
        (np.array([[0.0, 0, 0], [1, 0, 0]]), "usable points"),
        (np.array([[t, 2 * t, -t] for t in np.linspace(0, 1, 50)]), "collinear"),
        (np.ones((10, 3)), "coincide"),
    ],
)
def test_degenerate_inputs_raise_clearly(src: np.ndarray, reason: str) -> None:
    assert reason in degeneracy(src)
    with pytest.raises(DegenerateAlignmentError, match=reason):
        irls_sim3(src, 2 * src + 1)


def test_zero_weights_and_non_finite_points_are_ignored() -> None:
    rng = np.random.default_rng(5)
    true = random_sim3(rng)
    src = rng.normal(size=(100, 3))
    dst = apply_sim3(true, src)
    dst[:10] = np.nan
    w = np.ones(100)
    w[10:20] = 0.0
    dst[10:20] += 50.0
    fit = irls_sim3(src, dst, w)
    assert fit.n_points == 80
    assert _errors(fit.sim3, true)[1] < 1e-9
    with pytest.raises(ValueError, match="non-negative"):
        irls_sim3(src, dst, -w)
