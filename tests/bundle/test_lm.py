"""The Levenberg-Marquardt solver: its Jacobians, its convergence against Adam's on the same
objective, the iterative path for large camera systems, the prior and the stopping rules."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from merg3r_flow.bundle import BAOptions, KnownIntrinsics, bundle_adjust
from merg3r_flow.bundle import lm as lm_module
from merg3r_flow.bundle.adam import trainable_groups
from merg3r_flow.bundle.params import Observations
from merg3r_flow.bundle.solve import initial_state
from merg3r_flow.bundle.synthetic import SyntheticBA, pose_errors, synthetic_problem


@pytest.fixture(scope="module")
def syn() -> SyntheticBA:
    return synthetic_problem(12, 300, seed=1)


def _objective(result, syn: SyntheticBA, options: BAOptions) -> float:
    from merg3r_flow.bundle.losses import objective

    kept = result.obs_kept
    w = syn.problem.point_weight[syn.problem.obs_point[kept]]
    return objective(result.error_after[kept], w, options)


def _problem(syn: SyntheticBA, options: BAOptions, known=None):
    p = syn.problem
    state = initial_state(p, options, known)
    obs = Observations(camera=p.obs_camera, point=p.obs_point, xy=p.obs_xy,
                       weight=p.point_weight[p.obs_point])  # fmt: skip
    kf = None if known is None else np.stack([known.K[:, 0, 0], known.K[:, 1, 1]], axis=1)
    return lm_module._Problem(state, obs, options, trainable_groups(options, False), kf)


@pytest.mark.parametrize(
    ("model", "shared", "principal", "square"),
    [("PINHOLE", False, False, True), ("PINHOLE", False, False, False),
     ("PINHOLE", True, True, False), ("PINHOLE", True, True, True),
     ("SIMPLE_RADIAL", False, True, True), ("SIMPLE_RADIAL", True, False, True)],
)  # fmt: skip
def test_jacobians_match_finite_differences(
    model: str, shared: bool, principal: bool, square: bool
) -> None:
    syn = synthetic_problem(5, 40, k1=-0.05, seed=3)
    options = BAOptions(camera_model=model, shared_intrinsics=shared,
                        refine_principal_point=principal, square_pixels=square)  # fmt: skip
    prob = _problem(syn, options)
    v = prob.values
    r, J_pose, J_intr, J_point = prob.jacobians(v)
    n, g, p, k = prob.n, prob.g, prob.p, prob.k
    assert J_intr.shape[2] == k == (1 if square else 2) + 2 * principal + (model == "SIMPLE_RADIAL")
    h = 1e-6
    rng = np.random.default_rng(0)
    for _ in range(6):
        d_pose, d_intr, d_pt = (rng.normal(size=s) for s in ((n, 6), (g, k), (p, 3)))
        plus = prob.residuals(prob.step(v, h * d_pose, h * d_intr, h * d_pt))[0]
        minus = prob.residuals(prob.step(v, -h * d_pose, -h * d_intr, -h * d_pt))[0]
        numeric = (plus - minus) / (2 * h)
        analytic = (
            np.einsum("mri,mi->mr", J_pose, d_pose[prob.cam])
            + np.einsum("mri,mi->mr", J_intr, d_intr[prob.obs_group])
            + np.einsum("mri,mi->mr", J_point, d_pt[prob.pt])
        )
        np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-5 * np.abs(numeric).max())
    # the residuals are the projection errors of the stage's numpy camera model
    errors = np.linalg.norm(r, axis=1)
    from merg3r_flow.bundle.solve import state_errors

    p = syn.problem
    in_order = np.lexsort((p.obs_point, p.obs_camera))  # the solver's observation order
    np.testing.assert_allclose(errors, state_errors(p, initial_state(p, options))[in_order],
                               rtol=1e-9)  # fmt: skip


def test_lm_reaches_a_lower_objective_and_better_cameras_than_adam(syn: SyntheticBA) -> None:
    p = syn.problem
    # per-image focal lengths: the hardest coupling (each focal against its camera's depth)
    lm = bundle_adjust(p, BAOptions(shared_intrinsics=False))  # the default solver
    adam = bundle_adjust(p, BAOptions(solver="adam", shared_intrinsics=False))
    assert lm.info["stop"] in {"iterations", "function tolerance"} and lm.iterations <= 20
    assert lm.device == "cpu" and lm.history[0]["iteration"] == 0
    assert [h["iteration"] for h in lm.history] == list(range(lm.iterations + 1))
    losses = [h["loss"] for h in lm.history]
    assert all(b <= a for a, b in itertools.pairwise(losses))  # monotone
    opts = BAOptions()
    assert _objective(lm, syn, opts) < _objective(adam, syn, opts)
    rot0, pos0 = pose_errors(p.cam_from_world, syn.cam_from_world)
    rot_lm, pos_lm = pose_errors(lm.state.cam_from_world, syn.cam_from_world)
    rot_adam, pos_adam = pose_errors(adam.state.cam_from_world, syn.cam_from_world)
    assert rot_lm < 0.3 * rot0 and rot_lm <= rot_adam, (rot0, rot_lm, rot_adam)
    assert pos_lm < pos_adam, (pos0, pos_lm, pos_adam)
    f = lm.state.K()[:, 0, 0]
    assert np.mean(np.abs(f - 500.0)) < 0.3 * np.mean(np.abs(p.K[:, 0, 0] - 500.0))


def test_lm_on_the_least_squares_objective_matches_ceres(syn: SyntheticBA) -> None:
    """With no loss and no weights both Levenberg-Marquardt solvers minimise the same sum of
    squares: they reach the same RMS error."""
    same = BAOptions(loss="squared", confidence_weights=False, iterations=50)
    lm = bundle_adjust(syn.problem, same)
    ceres = bundle_adjust(syn.problem, same.model_copy(update={"solver": "ceres"}))

    def rms(r) -> float:
        return float(np.sqrt(np.mean(r.error_after[r.obs_kept] ** 2)))

    assert rms(lm) == pytest.approx(rms(ceres), rel=2e-3), (rms(lm), rms(ceres))


@pytest.mark.parametrize("shared", [False, True])
def test_iterative_solve_of_the_reduced_system_matches_the_dense_one(
    syn: SyntheticBA, shared: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Above DENSE_MAX unknowns the reduced camera system is solved by conjugate gradients on a
    sparse matrix: same steps, to the solver's tolerance."""
    options = BAOptions(iterations=8, shared_intrinsics=shared)
    dense = bundle_adjust(syn.problem, options)
    monkeypatch.setattr(lm_module, "DENSE_MAX", 0)
    monkeypatch.setattr(lm_module, "CG_TOLERANCE", 1e-10)
    iterative = bundle_adjust(syn.problem, options)
    np.testing.assert_allclose(
        iterative.state.cam_from_world, dense.state.cam_from_world, atol=1e-6
    )
    np.testing.assert_allclose(iterative.state.focal, dense.state.focal, rtol=1e-6)


def test_confidence_weights_change_the_optimum(syn: SyntheticBA) -> None:
    heavy = syn.problem.point_weight.copy()
    heavy[:150] = 100.0
    p = replace(syn.problem, point_weight=heavy)
    weighted = bundle_adjust(p, BAOptions(iterations=10))
    uniform = bundle_adjust(p, BAOptions(iterations=10, confidence_weights=False))
    plain = bundle_adjust(syn.problem, BAOptions(iterations=10, confidence_weights=False))
    assert not np.allclose(weighted.state.points, uniform.state.points)
    np.testing.assert_allclose(uniform.state.points, plain.state.points)


def test_focal_prior(syn: SyntheticBA) -> None:
    K = syn.K.copy()
    K[:, 0, 0] *= 1.1
    K[:, 1, 1] *= 1.1  # a wrong known focal: 550 px
    known = KnownIntrinsics(K=K, k1=np.zeros(len(K)), source="test")
    options = BAOptions(intrinsics_mode="prior")
    strong = bundle_adjust(syn.problem, options.model_copy(update={"prior_weight": 1e3}), known)
    weak = bundle_adjust(syn.problem, options.model_copy(update={"prior_weight": 1e-4}), known)
    assert np.all(np.abs(strong.state.focal[:, 0] - 550) < 5), strong.state.focal[:, 0]
    f_weak = weak.state.focal[:, 0]
    assert np.mean(np.abs(f_weak - 500)) < 0.5 * np.mean(np.abs(strong.state.focal[:, 0] - 500))
    # the prior term enters the objective the solver minimises: its history is monotone
    losses = [h["loss"] for h in strong.history]
    assert all(b <= a for a, b in itertools.pairwise(losses))


def test_stopping_rules() -> None:
    """A start at the optimum stops on the function tolerance at once; the iteration cap is
    honoured; the default cap is 20."""
    exact = synthetic_problem(6, 80, noise_px=0.0, rotation_noise_deg=0.0, centre_noise=0.0,
                              point_noise=0.0, focal_error=0.0, seed=5)  # fmt: skip
    r = bundle_adjust(exact.problem, BAOptions())
    assert r.info["stop"] in {"function tolerance", "no decrease"} and r.iterations < 20
    np.testing.assert_allclose(r.state.cam_from_world, exact.cam_from_world, atol=1e-6)
    capped = bundle_adjust(synthetic_problem(6, 80, seed=6).problem, BAOptions(iterations=3))
    assert capped.iterations == 3 and capped.info["stop"] == "iterations"
    assert BAOptions(solver="lm").max_iterations == 20
    assert BAOptions(solver="adam").max_iterations == 300
    assert BAOptions(solver="lm", iterations=7).max_iterations == 7


@pytest.mark.parametrize("solver", ["lm", "adam", "ceres"])
def test_square_pixels_keep_the_focal_ratio(syn: SyntheticBA, solver: str) -> None:
    """By default (square pixels) every solver refines one focal scale per camera: fx / fy stay
    at their start (1 here); turned off, fx and fy move apart (a weakly constrained direction
    that the separate fit uses to lower the objective)."""
    start = syn.problem.K[:, 0, 0] / syn.problem.K[:, 1, 1]
    square = bundle_adjust(syn.problem, BAOptions(solver=solver))
    K = square.state.K()
    np.testing.assert_allclose(K[:, 0, 0] / K[:, 1, 1], start, rtol=1e-9)
    assert np.abs(K[:, 0, 0] - syn.problem.K[:, 0, 0]).max() > 0.1  # the focal did move
    if solver == "lm":
        free = bundle_adjust(syn.problem, BAOptions(solver=solver, square_pixels=False))
        Kf = free.state.K()
        assert np.abs(Kf[:, 0, 0] / Kf[:, 1, 1] - 1).max() > 1e-4
        opts = BAOptions()
        assert _objective(free, syn, opts) < _objective(square, syn, opts)


def test_auto_takes_adam_above_the_lm_memory_limit(
    syn: SyntheticBA, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``solver: auto`` is lm up to LM_MAX_OBSERVATIONS kept observations and adam beyond; an
    unresolved auto has no iteration count."""
    from merg3r_flow.bundle import options as options_module

    auto = BAOptions()
    with pytest.raises(ValueError, match="resolve solver 'auto'"):
        _ = auto.max_iterations
    limit = options_module.LM_MAX_OBSERVATIONS
    assert auto.resolved(limit).solver == "lm" and auto.resolved(limit + 1).solver == "adam"
    assert BAOptions(solver="ceres").resolved(limit + 1).solver == "ceres"
    kept = syn.problem.num_observations
    monkeypatch.setattr(options_module, "LM_MAX_OBSERVATIONS", kept - 1)
    r = bundle_adjust(syn.problem, BAOptions(iterations=5))
    assert r.solver == "adam" and r.iterations == 5


def test_a_non_finite_start_is_a_one_line_input_error(syn: SyntheticBA) -> None:
    from merg3r_flow.errors import InputError

    points = syn.problem.points.copy()
    points[0] = np.inf
    bad = replace(syn.problem, points=points)
    state = initial_state(bad, BAOptions())
    p = bad
    obs = Observations(camera=p.obs_camera, point=p.obs_point, xy=p.obs_xy,
                       weight=p.point_weight[p.obs_point])  # fmt: skip
    with pytest.raises(InputError, match="not finite at the start"):
        lm_module.solve_lm(state, obs, BAOptions(solver="lm"))
