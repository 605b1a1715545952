"""Both solvers on synthetic problems with known truth, and every option path."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from merg3r_flow.bundle import BAOptions, BAProblem, KnownIntrinsics, bundle_adjust
from merg3r_flow.bundle.synthetic import SyntheticBA, pose_errors, synthetic_problem
from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.geometry.rotations import rotation_angle
from merg3r_flow.geometry.sim3 import umeyama

TRUE_F = 500.0


#: fewer steps for the option paths (the defaults are tested on their own)
SHORT = {"iterations": 150}


@pytest.fixture(scope="module")
def syn() -> SyntheticBA:
    return synthetic_problem(12, 300, seed=1)


@pytest.fixture(scope="module")
def adam_default(syn: SyntheticBA):
    """Adam with the paper's defaults on ``syn``."""
    return bundle_adjust(syn.problem, BAOptions(solver="adam"))


@pytest.fixture(scope="module")
def outliers() -> SyntheticBA:
    return synthetic_problem(12, 300, outlier_fraction=0.05, seed=4)


def _kept_mean(result, mask=None) -> float:
    keep = result.obs_kept if mask is None else result.obs_kept & mask
    return float(np.mean(result.error_after[keep]))


def _focal_error(K: np.ndarray) -> float:
    return float(np.mean(np.abs(K[:, 0, 0] - TRUE_F)))


def test_adam_reduces_reprojection_pose_and_focal_errors(syn: SyntheticBA, adam_default) -> None:
    p = syn.problem
    r = adam_default
    k = r.obs_kept
    assert k.all() and r.prefiltered == 0 and r.camera_optimised.all()
    before, after = np.mean(r.error_before[k]), np.mean(r.error_after[k])
    noise = 0.5 * np.sqrt(np.pi / 2)  # mean norm of the 2D Gaussian pixel noise
    assert before > 4.0 and after < 1.1 * noise, (before, after)
    # per-image focal lengths leave a focal-depth ambiguity that 300 Adam steps do not fully
    # resolve, so camera centres are checked with shared intrinsics (test_shared_intrinsics)
    rot0 = pose_errors(p.cam_from_world, syn.cam_from_world)[0]
    rot1 = pose_errors(r.state.cam_from_world, syn.cam_from_world)[0]
    assert rot1 < 0.3 * rot0, (rot0, rot1)
    assert _focal_error(r.state.K()) < 0.5 * _focal_error(p.K)
    h = r.history
    assert [row["iteration"] for row in h] == [*range(0, 300, 10), 300]
    assert h[0]["mean_error"] == pytest.approx(before, rel=1e-4)
    assert h[-1]["mean_error"] == pytest.approx(after, rel=1e-3)
    assert h[0]["learning_rate"] == pytest.approx(3e-3) and h[-1]["learning_rate"] < 1e-9
    assert h[-1]["loss"] < h[0]["loss"] and r.iterations == 300 and r.device == "cpu"
    # re-anchored: the refined centres sit on the initial ones (no gauge drift)
    initial = replace(r.state, cam_from_world=p.cam_from_world).centres()
    s, R, _ = umeyama(r.state.centres(), initial)
    assert abs(s - 1) < 1e-3 and np.degrees(rotation_angle(R)) < 0.05


def test_ceres_reaches_at_least_adams_error(syn: SyntheticBA, adam_default) -> None:
    p = syn.problem
    adam = adam_default
    ceres = bundle_adjust(p, BAOptions(solver="ceres"))
    assert ceres.iterations >= 1 and ceres.info["ceres_loss"] == "CAUCHY"
    assert [h["iteration"] for h in ceres.history] == [0, ceres.iterations]
    assert ceres.history[0]["learning_rate"] is None
    assert _kept_mean(ceres) <= _kept_mean(adam) + 1e-3, (_kept_mean(ceres), _kept_mean(adam))
    assert (
        pose_errors(ceres.state.cam_from_world, syn.cam_from_world)[0]
        < pose_errors(p.cam_from_world, syn.cam_from_world)[0]
    )
    # the identical objective (unweighted sum of squares): LM reaches at least Adam's RMS
    same = BAOptions(solver="adam", loss="squared", confidence_weights=False)
    adam_sq = bundle_adjust(p, same)
    ceres_sq = bundle_adjust(p, same.model_copy(update={"solver": "ceres"}))
    assert ceres_sq.info["ceres_loss"] == "TRIVIAL"

    def rms(r) -> float:
        return float(np.sqrt(np.mean(r.error_after[r.obs_kept] ** 2)))

    assert rms(ceres_sq) <= rms(adam_sq) + 1e-4, (rms(ceres_sq), rms(adam_sq))


@pytest.mark.parametrize("solver", ["adam", "lm", "ceres"])
def test_simple_radial_recovers_k1(solver: str) -> None:
    syn = synthetic_problem(12, 300, k1=-0.1, seed=2)
    pinhole = bundle_adjust(syn.problem, BAOptions(solver=solver, **SHORT))
    radial = bundle_adjust(syn.problem, BAOptions(solver=solver, camera_model="SIMPLE_RADIAL"))
    assert np.all(pinhole.state.k1 == 0)
    # per image, k1 trades off against the focal length; shared, it is pinned down (below)
    assert np.all(radial.state.k1 < -0.03) and np.median(np.abs(radial.state.k1 + 0.1)) < 0.04
    K = radial.state.K()
    assert np.array_equal(K[:, 0, 0], K[:, 1, 1])  # one focal
    assert _kept_mean(radial) < _kept_mean(pinhole)
    fixed_k = bundle_adjust(
        syn.problem, BAOptions(solver=solver, camera_model="SIMPLE_RADIAL",
                               refine_distortion=False, iterations=20),
    )  # fmt: skip
    assert np.all(fixed_k.state.k1 == 0)
    shared = bundle_adjust(
        syn.problem,
        BAOptions(solver=solver, camera_model="SIMPLE_RADIAL", shared_intrinsics=True, **SHORT),
    )
    assert abs(shared.state.k1[0] + 0.1) < 0.01, shared.state.k1


@pytest.mark.parametrize("solver", ["adam", "lm", "ceres"])
def test_shared_intrinsics(syn: SyntheticBA, solver: str) -> None:
    r = bundle_adjust(syn.problem, BAOptions(solver=solver, shared_intrinsics=True, **SHORT))
    assert r.state.num_groups == 1 and np.all(r.state.group == 0)
    K = r.state.K()
    assert np.allclose(K, K[0]) and abs(K[0, 0, 0] - TRUE_F) < 0.3 * _focal_error(syn.problem.K)
    rot0, pos0 = pose_errors(syn.problem.cam_from_world, syn.cam_from_world)
    rot1, pos1 = pose_errors(r.state.cam_from_world, syn.cam_from_world)
    assert rot1 < 0.4 * rot0 and pos1 < 0.4 * pos0, (rot0, rot1, pos0, pos1)
    bad = replace(syn.problem, width=syn.problem.width.copy())
    bad.width[0] = 800
    with pytest.raises(ConfigError, match="shared_intrinsics"):
        bundle_adjust(bad, BAOptions(shared_intrinsics=True))


@pytest.fixture(scope="module")
def squared_on_outliers(outliers: SyntheticBA):
    return bundle_adjust(outliers.problem, BAOptions(loss="squared", **SHORT))


def test_prefilter_drops_the_outliers(outliers: SyntheticBA, squared_on_outliers) -> None:
    syn = outliers
    inlier = ~syn.outlier
    r = bundle_adjust(syn.problem, BAOptions(loss="squared", prefilter_px=25.0, **SHORT))
    dropped = ~r.obs_kept
    assert r.prefiltered >= 0.8 * syn.outlier.sum() and dropped.sum() >= r.prefiltered
    assert (dropped & inlier).sum() < 0.01 * inlier.sum()  # inliers survive the filter
    assert np.all(r.error_before[dropped & ~r.obs_kept & (r.error_before <= 25)] >= 0)
    plain = squared_on_outliers
    assert _kept_mean(r, inlier) < 0.7, _kept_mean(r, inlier)
    assert _kept_mean(plain, inlier) > 2 * _kept_mean(r, inlier)
    with pytest.raises(InputError, match="prefilter"):
        bundle_adjust(syn.problem, BAOptions(prefilter_px=1e-3))


@pytest.mark.parametrize("loss", ["huber", "cauchy", "power"])
def test_robust_losses_resist_outliers(
    outliers: SyntheticBA, squared_on_outliers, loss: str
) -> None:
    syn = outliers
    inlier = ~syn.outlier
    robust = bundle_adjust(syn.problem, BAOptions(loss=loss, loss_scale=2.0, **SHORT))
    squared = squared_on_outliers
    assert _kept_mean(robust, inlier) < 0.8 < _kept_mean(squared, inlier)
    rot_r = pose_errors(robust.state.cam_from_world, syn.cam_from_world)[0]
    rot_s = pose_errors(squared.state.cam_from_world, syn.cam_from_world)[0]
    assert rot_r < 0.5 * rot_s


def _known(syn: SyntheticBA, scale: float = 1.0) -> KnownIntrinsics:
    K = syn.K.copy()
    K[:, 0, 0] *= scale
    K[:, 1, 1] *= scale
    return KnownIntrinsics(K=K, k1=np.zeros(len(K)), source="test")


@pytest.mark.parametrize("solver", ["adam", "lm", "ceres"])
def test_fixed_known_intrinsics_are_kept(syn: SyntheticBA, adam_default, solver: str) -> None:
    known = _known(syn)
    r = bundle_adjust(syn.problem, BAOptions(solver=solver), known)
    np.testing.assert_array_equal(r.state.K(), known.K)
    assert _kept_mean(r) < 0.7
    free = adam_default
    if solver == "ceres":
        free = bundle_adjust(syn.problem, BAOptions(solver=solver))
    rot_fixed = pose_errors(r.state.cam_from_world, syn.cam_from_world)[0]
    assert rot_fixed <= pose_errors(free.state.cam_from_world, syn.cam_from_world)[0] + 0.02


def test_focal_prior_pulls_towards_the_known_focal(syn: SyntheticBA) -> None:
    known = _known(syn, 1.1)  # a wrong known focal: 550 px
    options = BAOptions(intrinsics_mode="prior", iterations=150)
    strong = bundle_adjust(syn.problem, options.model_copy(update={"prior_weight": 1e3}), known)
    weak = bundle_adjust(syn.problem, options.model_copy(update={"prior_weight": 1e-4}), known)
    f_strong, f_weak = strong.state.focal[:, 0], weak.state.focal[:, 0]
    assert np.all(np.abs(f_strong - 550) < 5), f_strong
    assert np.mean(np.abs(f_weak - TRUE_F)) < 0.5 * np.mean(np.abs(f_strong - TRUE_F))
    assert _kept_mean(weak) < _kept_mean(strong)
    with pytest.raises(ConfigError, match="prior"):
        bundle_adjust(syn.problem, BAOptions(solver="ceres", intrinsics_mode="prior"), known)


@pytest.mark.parametrize("solver", ["adam", "lm", "ceres"])
def test_principal_point_refined_only_on_request(syn: SyntheticBA, solver: str) -> None:
    K = syn.problem.K.copy()
    K[:, 0, 2] += 6.0
    K[:, 1, 2] -= 4.0
    p = replace(syn.problem, K=K)
    truth = syn.K[0, :2, 2]
    kept = bundle_adjust(p, BAOptions(solver=solver, shared_intrinsics=True, iterations=20))
    np.testing.assert_allclose(kept.state.principal[0], truth + np.array([6.0, -4.0]))
    moved = bundle_adjust(
        p, BAOptions(solver=solver, shared_intrinsics=True, refine_principal_point=True)
    )
    err0 = np.linalg.norm(kept.state.principal[0] - truth)
    assert np.linalg.norm(moved.state.principal[0] - truth) < 0.5 * err0
    no_focal = bundle_adjust(
        p, BAOptions(solver=solver, refine_focal=False, shared_intrinsics=False, iterations=20)
    )
    np.testing.assert_allclose(no_focal.state.focal[:, 0], p.K[:, 0, 0])


def test_schedule_logging_and_weights(syn: SyntheticBA) -> None:
    r = bundle_adjust(
        syn.problem, BAOptions(solver="adam", schedule="constant", iterations=40, log_every=7)
    )
    assert [h["iteration"] for h in r.history] == [0, 7, 14, 21, 28, 35, 40]
    assert all(h["learning_rate"] == pytest.approx(3e-3) for h in r.history)
    heavy = syn.problem.point_weight.copy()
    heavy[:150] = 100.0  # confidence weights change the optimum ...
    p = replace(syn.problem, point_weight=heavy)
    weighted = bundle_adjust(p, BAOptions(solver="adam", iterations=60))
    uniform = bundle_adjust(p, BAOptions(solver="adam", iterations=60, confidence_weights=False))
    plain = bundle_adjust(
        syn.problem, BAOptions(solver="adam", iterations=60, confidence_weights=False)
    )
    assert not np.allclose(weighted.state.points, uniform.state.points)
    np.testing.assert_allclose(uniform.state.points, plain.state.points)  # ... unless off
    zero = replace(syn.problem, point_weight=np.zeros(syn.problem.num_points))
    with pytest.raises(InputError, match="confidence"):
        bundle_adjust(zero, BAOptions(iterations=5))


def test_selection_of_cameras_points_and_observations(syn: SyntheticBA) -> None:
    p = syn.problem
    n = p.num_cameras
    # an extra registered camera seen by nobody, one observation without camera, one point
    # seen once, one point behind its camera
    extra = np.concatenate([p.cam_from_world, p.cam_from_world[:1]])
    lone = np.array([[0.0, 0.0, 100.0]])
    behind = (
        -p.cam_from_world[0, :, :3].T @ p.cam_from_world[0, :, 3] - 3.0 * p.cam_from_world[0, 2, :3]
    )
    pts = np.concatenate([p.points, lone, behind[None]])
    P = len(pts)
    q = replace(
        p, cam_from_world=extra, K=np.concatenate([p.K, p.K[:1]]), k1=np.zeros(n + 1),
        width=np.append(p.width, 640), height=np.append(p.height, 480), points=pts,
        point_weight=np.append(p.point_weight, [1.0, 1.0]),
        obs_camera=np.append(p.obs_camera, [-1, 0, 0, 1]),
        obs_point=np.append(p.obs_point, [0, P - 2, P - 1, P - 1]),
        obs_xy=np.concatenate([p.obs_xy, [[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [4.0, 4.0]]]),
    )  # fmt: skip
    r = bundle_adjust(q, BAOptions(iterations=30))
    assert not r.camera_optimised[n] and r.camera_optimised[:n].all()
    np.testing.assert_array_equal(r.state.cam_from_world[n], extra[n])  # untouched
    assert not r.point_kept[P - 2] and not r.point_kept[P - 1] and r.point_kept[: P - 2].all()
    np.testing.assert_array_equal(r.state.points[P - 2 :], pts[P - 2 :])
    tail = slice(p.num_observations, None)
    assert r.obs_kept[tail].tolist() == [False] * 4
    assert np.isnan(r.error_before[-4]) and np.isinf(r.error_before[-2])
    # behind the camera counts as prefiltered, no camera does not
    assert r.prefiltered == np.isinf(r.error_before).sum() >= 1


def test_bad_inputs() -> None:
    syn = synthetic_problem(4, 30, seed=0)
    p = syn.problem
    pts = p.points.copy()
    pts[0, 0] = np.nan
    with pytest.raises(InputError, match="points"):
        bundle_adjust(replace(p, points=pts), BAOptions())
    with pytest.raises(InputError, match="tracks"):
        bundle_adjust(replace(p, obs_point=p.obs_point + 1000), BAOptions())
    one = replace(p, obs_camera=np.zeros_like(p.obs_camera))
    with pytest.raises(InputError, match="2\\+ cameras"):
        bundle_adjust(one, BAOptions())
    assert isinstance(p, BAProblem)


def test_adam_matches_torch_optim_adam_step_for_step() -> None:
    """Our Adam (written out to avoid importing torch.optim) is torch's update exactly."""
    import math

    import torch

    from merg3r_flow.bundle.adam import Adam

    torch.manual_seed(0)
    ours_p = [torch.randn(7, dtype=torch.float64, requires_grad=True) for _ in range(2)]
    ref_p = [p.detach().clone().requires_grad_(True) for p in ours_p]
    ours, ref = Adam(ours_p), torch.optim.Adam(ref_p, lr=0.01)
    for step in range(40):
        lr = 0.01 * (1 + math.cos(math.pi * step / 40)) / 2
        for group in ref.param_groups:
            group["lr"] = lr
        ours.zero_grad()
        (ours_p[0] ** 3 + ours_p[1].sin()).sum().backward()
        ours.step(lr)
        ref.zero_grad()
        (ref_p[0] ** 3 + ref_p[1].sin()).sum().backward()
        ref.step()
    for a, b in zip(ours_p, ref_p, strict=True):  # torch's foreach kernels round differently
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_auto_intrinsics_are_one_set_per_physical_camera() -> None:
    """``shared_intrinsics: auto`` (the default) groups the images by size and camera key: one
    start focal (the members' median) per group; true is one group, false one per image."""
    from dataclasses import replace

    from merg3r_flow.bundle.solve import initial_state

    p = synthetic_problem(6, 50, seed=2).problem
    width = np.array([640, 640, 640, 640, 320, 320])
    key = np.array([0, 0, 1, 1, 0, 0])
    q = replace(p, width=width, camera_key=key)
    state = initial_state(q, BAOptions())
    assert state.group.tolist() == [0, 0, 1, 1, 2, 2]  # numbered by their first image
    np.testing.assert_allclose(state.focal[0], np.median(p.K[:2, [0, 1], [0, 1]], axis=0))
    # without keys: one camera per image size
    assert initial_state(replace(q, camera_key=None), BAOptions()).group.tolist() == [
        0, 0, 0, 0, 1, 1]  # fmt: skip
    assert initial_state(p, BAOptions(shared_intrinsics=False)).group.tolist() == list(range(6))
    assert initial_state(p, BAOptions(shared_intrinsics=True)).group.tolist() == [0] * 6
    # one camera: the adjustment refines one focal
    result = bundle_adjust(p, BAOptions())
    assert result.state.num_groups == 1


def test_auto_intrinsics_split_a_camera_whose_estimates_disagree() -> None:
    """Images that size and EXIF call one camera but whose start focal lengths differ by more
    than ``auto_focal_spread`` (a zoom lens, photos that merely share a size) get separate
    sets; estimates of one camera from different subsets (a few percent apart) stay one."""
    from dataclasses import replace

    from merg3r_flow.bundle.solve import initial_state

    p = synthetic_problem(6, 50, seed=2).problem
    focal = np.array([500.0, 520.0, 560.0, 600.0, 700.0, 500.0])
    K = p.K.copy()
    K[:, 0, 0], K[:, 1, 1] = focal, focal
    q = replace(p, K=K, camera_key=np.zeros(6, np.int64))
    state = initial_state(q, BAOptions())
    # runs within 10% of their smallest: {500, 500, 520}, {560, 600}, {700}
    assert state.group.tolist() == [0, 0, 1, 1, 2, 0]
    np.testing.assert_allclose(state.focal[:, 0], [500.0, 580.0, 700.0])
    assert initial_state(q, BAOptions(auto_focal_spread=0.5)).group.tolist() == [0] * 6
    assert initial_state(q, BAOptions(auto_focal_spread=0.0)).group.tolist() == [
        0, 1, 2, 3, 4, 0]  # fmt: skip
    # a size or key boundary is never crossed, whatever the focal lengths
    key = np.array([0, 0, 0, 1, 1, 1])
    wide = BAOptions(auto_focal_spread=1.0)
    assert initial_state(replace(q, camera_key=key), wide).group.tolist() == [0, 0, 0, 1, 1, 1]


def test_adam_in_blocks_of_observations_is_adam_on_the_whole(
    syn: SyntheticBA, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The data term evaluated and back-propagated a block of observations at a time (bounded
    autograd memory on large problems) gives the solution and history of one block, to float
    precision (float32 sums in another order), with the focal prior's term added once."""
    import merg3r_flow.bundle.adam as adam

    known = _known(syn, 1.1)
    options = BAOptions(solver="adam", intrinsics_mode="prior", iterations=60)
    whole = bundle_adjust(syn.problem, options, known)
    monkeypatch.setattr(adam, "OBSERVATIONS_PER_BLOCK", 257)  # not a divisor of the count
    assert len(syn.problem.obs_point) > 4 * 257
    blocked = bundle_adjust(syn.problem, options, known)
    np.testing.assert_allclose(
        blocked.state.cam_from_world, whole.state.cam_from_world, rtol=0, atol=1e-5
    )
    np.testing.assert_allclose(blocked.state.points, whole.state.points, rtol=0, atol=1e-3)
    np.testing.assert_allclose(blocked.state.focal, whole.state.focal, rtol=1e-5)
    for a, b in zip(blocked.history, whole.history, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4)
        assert a["median_error"] == pytest.approx(b["median_error"], rel=1e-3)
