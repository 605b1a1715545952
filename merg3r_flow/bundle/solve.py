"""Bundle adjustment of a :class:`BAProblem`: start values, observation selection, solver,
re-anchoring, errors before and after.

1. Start values: the problem's intrinsics (or the known ones) in the chosen camera model
   (SIMPLE_RADIAL starts at ``f = sqrt(fx fy)``); shared intrinsics start at the median of the
   cameras' values. ``shared_intrinsics: auto`` groups the images by size and camera key (and,
   with known intrinsics, equal values), then splits a group whose start focal lengths spread
   beyond ``auto_focal_spread``.
2. Observations: the error of every observation at the start is measured; those behind their
   camera (infinite error) and, with ``prefilter_px``, those above it are dropped (both are
   counted as ``prefiltered``); tracks left with fewer than 2 observations are dropped with
   their observations. Cameras without a kept observation are not optimised (they keep their
   input camera; with shared intrinsics, the refined shared intrinsics).
3. The solver (:mod:`~merg3r_flow.bundle.adam` or :mod:`~merg3r_flow.bundle.ceres`) refines
   the kept cameras, points and intrinsics.
4. Re-anchoring: the refined cameras and points are moved by the Sim(3) that best maps the
   refined camera centres onto the initial ones (least squares, Umeyama), so the output stays in
   the input world frame (a bundle adjustment is free only up to this gauge); skipped when the
   centres are (nearly) collinear.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from merg3r_flow.bundle.options import BAOptions
from merg3r_flow.bundle.params import Observations
from merg3r_flow.bundle.problem import BAProblem, CameraState, KnownIntrinsics
from merg3r_flow.bundle.projection import reprojection_errors
from merg3r_flow.errors import ConfigError, InputError, option_hint

if TYPE_CHECKING:
    import torch

MIN_TRACK_LENGTH = 2


@dataclass(frozen=True)
class BAResult:
    """The outcome of :func:`bundle_adjust`.

    Attributes:
        state: every camera and point after the adjustment (world frame of the input); points
            of dropped tracks keep their input position.
        camera_optimised: [N] bool, the camera had kept observations.
        point_kept: [P] bool, the track was adjusted.
        obs_kept: [M] bool, the observation was used.
        error_before: [M] float64 pixels at the start (inf: behind the camera; nan: no camera).
        error_after: [M] float64 pixels after the adjustment (same conventions).
        prefiltered: observations dropped at the start (behind the camera or over the filter).
        history: rows of :class:`~merg3r_flow.schemas.bundle.BAHistoryRow` as dicts.
        iterations: solver iterations.
        solver: the solver that ran ('auto' resolved).
        wall_time_s: solver time, seconds.
        device: the device that computed.
        info: solver details.
    """

    state: CameraState
    camera_optimised: np.ndarray
    point_kept: np.ndarray
    obs_kept: np.ndarray
    error_before: np.ndarray
    error_after: np.ndarray
    prefiltered: int
    history: list[dict[str, Any]]
    iterations: int
    solver: str
    wall_time_s: float
    device: str
    info: dict[str, Any]


def _model_intrinsics(
    K: np.ndarray, k1: np.ndarray, camera_model: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[N, 2] focal, [N, 2] principal point, [N] k1 in the camera model."""
    focal = np.stack([K[:, 0, 0], K[:, 1, 1]], axis=1)
    if camera_model == "SIMPLE_RADIAL":
        focal = np.repeat(np.sqrt(focal.prod(axis=1))[:, None], 2, axis=1)
        k = np.asarray(k1, np.float64).copy()
    else:
        k = np.zeros(len(K))
    return focal, np.stack([K[:, 0, 2], K[:, 1, 2]], axis=1), k


def _group_median(values: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Per group the median of its members' ``values`` [N, ...] -> [G, ...] (``group`` [N]:
    0..G-1, each used)."""
    order = np.argsort(group, kind="stable")
    bounds = np.cumsum(np.bincount(group))[:-1]
    return np.stack([np.median(part, axis=0) for part in np.split(values[order], bounds)])


def _split_by_focal(group: np.ndarray, focal: np.ndarray, spread: float) -> np.ndarray:
    """[N] ``group`` (any labels) split where its members' focal lengths disagree, numbered
    0..G-1 in the order of each group's first image.

    Within a group, members sorted by focal length ``sqrt(fx fy)`` (``focal`` [N, 2], pixels)
    form runs: a run ends before the first member whose focal exceeds the run's smallest by
    more than the fraction ``spread`` (so a run spans at most ``1 + spread``).
    """
    f = np.sqrt(np.prod(np.maximum(focal, 1e-12), axis=1))
    label = np.empty(len(group), np.int64)
    count = 0
    for g in np.unique(group):
        members = np.flatnonzero(group == g)
        members = members[np.argsort(f[members], kind="stable")]
        start = f[members[0]]
        for i in members:
            if f[i] > start * (1.0 + spread):
                count, start = count + 1, f[i]
            label[i] = count
        count += 1
    _, first, inverse = np.unique(label, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inverse.reshape(-1)]


def initial_state(
    problem: BAProblem, options: BAOptions, known: KnownIntrinsics | None = None
) -> CameraState:
    """The start values of every variable (see the module docstring).

    Raises:
        ConfigError: shared intrinsics over images of different sizes.
    """
    K, k1 = (known.K, known.k1) if known is not None else (problem.K, problem.k1)
    focal, principal, k = _model_intrinsics(K, k1, options.camera_model)
    n = problem.num_cameras
    if options.shared_intrinsics == "auto" and n:
        key = np.zeros(n, np.int64) if problem.camera_key is None else problem.camera_key
        columns = [problem.width, problem.height, key]
        if known is not None:  # known intrinsics: only images with equal ones share a set
            columns += [*focal.T, *principal.T, k]
        rows = np.stack(columns, axis=1).astype(np.float64)
        _, inverse = np.unique(rows.reshape(n, -1), axis=0, return_inverse=True)
        group = _split_by_focal(inverse.reshape(n), focal, options.auto_focal_spread)
        focal, principal, k = (_group_median(v, group) for v in (focal, principal, k))
    elif options.shared_intrinsics is True and n:
        sizes = set(zip(problem.width.tolist(), problem.height.tolist(), strict=True))
        if len(sizes) > 1:
            shown = ", ".join(f"{w}x{h}" for w, h in sorted(sizes)[:4])
            raise ConfigError(
                f"shared_intrinsics: the images have {len(sizes)} different sizes ({shown}); "
                "use per-image intrinsics (--shared-intrinsics false) or one per camera (auto)"
            )
        group = np.zeros(n, np.int64)
        focal, principal, k = (_group_median(v, group) for v in (focal, principal, k))
    else:
        group = np.arange(n, dtype=np.int64)
    return CameraState(
        cam_from_world=np.asarray(problem.cam_from_world, np.float64).copy(),
        group=group, focal=focal, principal=principal, k1=k,
        points=np.asarray(problem.points, np.float64).copy(),
    )  # fmt: skip


def state_errors(problem: BAProblem, state: CameraState) -> np.ndarray:
    """[M] reprojection errors of every observation of ``problem`` under ``state``, pixels."""
    return reprojection_errors(
        state.cam_from_world, state.K(), state.camera_k1(), state.points,
        problem.obs_camera, problem.obs_point, problem.obs_xy,
    )  # fmt: skip


def select_observations(
    problem: BAProblem, errors: np.ndarray, options: BAOptions
) -> tuple[np.ndarray, np.ndarray, int]:
    """(obs_kept [M], point_kept [P], prefiltered count) from the start errors [M]."""
    has_camera = problem.obs_camera >= 0
    valid = has_camera & np.isfinite(errors)
    if options.prefilter_px is not None:
        valid &= errors <= options.prefilter_px
    prefiltered = int((has_camera & ~valid).sum())
    counts = np.bincount(problem.obs_point[valid], minlength=problem.num_points)
    point_kept = counts >= MIN_TRACK_LENGTH
    return valid & point_kept[problem.obs_point], point_kept, prefiltered


def reanchor(before: CameraState, after: CameraState) -> CameraState:
    """``after`` moved by the Sim(3) mapping its camera centres onto those of ``before``."""
    from merg3r_flow.geometry.sim3 import apply_sim3, transform_poses, umeyama

    src, dst = after.centres(), before.centres()
    if len(dst) < 3:
        return after
    sv = np.linalg.svd(dst - dst.mean(0), compute_uv=False)
    if sv[1] <= 1e-6 * sv[0]:
        return after
    sim = umeyama(src, dst)
    return replace(
        after,
        cam_from_world=transform_poses(after.cam_from_world, sim),
        points=apply_sim3(sim, after.points),
    )


def known_focal(known: KnownIntrinsics, camera_model: str) -> np.ndarray:
    """[N, 2] known (fx, fy) in the camera model (SIMPLE_RADIAL: sqrt(fx fy) twice)."""
    return _model_intrinsics(known.K, known.k1, camera_model)[0]


def bundle_adjust(
    problem: BAProblem,
    options: BAOptions,
    known: KnownIntrinsics | None = None,
    *,
    device: str = "cpu",
    dtype: torch.dtype | None = None,
) -> BAResult:
    """Adjust the cameras, intrinsics and points of ``problem``.

    Args:
        problem: cameras, points and observations (validated here).
        options: objective, solver and refinement options.
        known: user intrinsics of every camera; ``options.intrinsics_mode`` says whether they
            are fixed or a prior.
        device: torch device of the Adam solver.
        dtype: Adam's compute precision (float32 when None).

    Raises:
        InputError: nothing to adjust (fewer than 2 cameras with kept observations, or no
            track), or the solver diverged.
        ConfigError: an impossible option combination.
    """
    from merg3r_flow.bundle.adam import solve_adam
    from merg3r_flow.bundle.ceres import solve_ceres
    from merg3r_flow.bundle.lm import solve_lm

    problem.validate()
    options.check_known_intrinsics(known is not None)
    state0 = initial_state(problem, options, known)
    before = state_errors(problem, state0)
    obs_kept, point_kept, prefiltered = select_observations(problem, before, options)
    cameras = np.unique(problem.obs_camera[obs_kept])
    points = np.flatnonzero(point_kept)
    if len(cameras) < 2 or not len(points):
        hint = " (raise --prefilter-px)" if options.prefilter_px is not None else ""
        raise InputError(
            f"bundle adjustment needs tracks seen by 2+ cameras: {int(obs_kept.sum())} of "
            f"{problem.num_observations} observations usable, {len(cameras)} cameras{hint}"
        )
    cam_row = np.full(problem.num_cameras, -1, np.int64)
    cam_row[cameras] = np.arange(len(cameras))
    pt_row = np.full(problem.num_points, -1, np.int64)
    pt_row[points] = np.arange(len(points))
    weights = problem.point_weight[problem.obs_point[obs_kept]]
    if not options.confidence_weights:
        weights = np.ones_like(weights)
    options = options.resolved(int(obs_kept.sum()))
    if options.solver != "ceres" and not weights.sum() > 0:
        raise InputError(
            "every kept track has confidence 0; pass "
            + option_hint("bundle-adjust", "confidence_weights", False)
        )
    obs = Observations(
        camera=cam_row[problem.obs_camera[obs_kept]],
        point=pt_row[problem.obs_point[obs_kept]],
        xy=np.asarray(problem.obs_xy, np.float64)[obs_kept],
        weight=np.asarray(weights, np.float64),
    )
    sub, groups = state0.subset(cameras, points)
    fixed = known is not None and options.intrinsics_mode == "fixed"
    prior = None
    if known is not None and options.intrinsics_mode == "prior":
        prior = known_focal(known, options.camera_model)[cameras]
    t0 = time.perf_counter()
    if options.solver == "ceres":
        out = solve_ceres(
            sub, obs, options, problem.width[cameras], problem.height[cameras],
            fixed_intrinsics=fixed,
        )  # fmt: skip
    elif options.solver == "lm":
        out = solve_lm(sub, obs, options, fixed_intrinsics=fixed, known_focal=prior)
    elif options.solver == "adam":
        out = solve_adam(
            sub, obs, options, fixed_intrinsics=fixed, known_focal=prior, device=device,
            dtype=dtype,
        )  # fmt: skip
    wall = time.perf_counter() - t0
    refined = reanchor(sub, out.state)
    final = state0.merge(refined, cameras, points, groups)
    optimised = np.zeros(problem.num_cameras, bool)
    optimised[cameras] = True
    return BAResult(
        state=final, camera_optimised=optimised, point_kept=point_kept, obs_kept=obs_kept,
        error_before=before, error_after=state_errors(problem, final), prefiltered=prefiltered,
        history=out.history, iterations=out.iterations, solver=options.solver,
        wall_time_s=wall, device=out.device,
        info=out.info,
    )  # fmt: skip
