"""Second-order bundle adjustment of the same problem by pycolmap (Ceres, Levenberg-Marquardt).

The (sub)problem becomes a pycolmap Reconstruction (COLMAP 4 recipe: per intrinsics group one
camera and one rig, per image one frame of its group's rig; principal points and observations
shifted by +0.5 to COLMAP pixel centres by :mod:`merg3r_flow.geometry.cameras`) and is solved by
``pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve()`` (what
``pycolmap.bundle_adjustment`` runs, plus the summary), with the gauge fixed by two cameras
(``BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD``; the result is re-anchored afterwards like
Adam's, see :mod:`merg3r_flow.bundle.solve`).

Where it differs from the Adam objective, honestly:

- no per-track confidence weights (every residual has weight 1);
- no power loss: ``power`` uses Ceres' CAUCHY loss with ``loss_scale`` (``squared``, ``huber``
  and ``cauchy`` are Ceres' TRIVIAL, HUBER and CAUCHY with the same scale, the same functions
  of the squared pixel error as :mod:`merg3r_flow.bundle.losses`);
- no focal prior (``intrinsics_mode prior`` is refused);
- square pixels (the default) as COLMAP's SIMPLE_PINHOLE: fx = fy, where Adam and
  Levenberg-Marquardt keep the starting ratio;
- it stops on Ceres' tolerances (relative cost decrease ``1e-6``, gradient ``1e-4``) or after
  ``iterations`` Levenberg-Marquardt iterations.

The history has two rows, the start and the end, with the objective of
:mod:`merg3r_flow.bundle.losses` (confidence-weighted, with the chosen loss) for comparison
with Adam's.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from merg3r_flow.bundle.adam import SolveOutput
from merg3r_flow.bundle.losses import CERES_LOSS, objective
from merg3r_flow.bundle.options import BAOptions
from merg3r_flow.bundle.params import Observations
from merg3r_flow.bundle.problem import CameraState
from merg3r_flow.bundle.projection import reprojection_errors
from merg3r_flow.geometry.cameras import K_from_colmap_params, colmap_from_opencv_pixels

if TYPE_CHECKING:
    import pycolmap


def ceres_camera_model(options: BAOptions, fixed_intrinsics: bool = False) -> str:
    """The COLMAP camera model that pycolmap refines: PINHOLE with square pixels becomes
    SIMPLE_PINHOLE (one focal, ``f = sqrt(fx fy)``: pycolmap cannot keep another ratio), except
    for fixed known intrinsics, which are kept as given."""
    if options.camera_model == "PINHOLE" and options.square_pixels and not fixed_intrinsics:
        return "SIMPLE_PINHOLE"
    return options.camera_model


def build_ba_reconstruction(
    state: CameraState,
    obs: Observations,
    camera_model: str,
    width: np.ndarray,
    height: np.ndarray,
) -> tuple[pycolmap.Reconstruction, list[int]]:
    """A reconstruction of the problem; also the point3D id of each point row.

    Camera ``g + 1`` holds group ``g``'s intrinsics, image/frame ``i + 1`` camera row ``i``.
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    for g in range(state.num_groups):
        fx, fy = state.focal[g]
        cx, cy = colmap_from_opencv_pixels(state.principal[g])
        if camera_model == "SIMPLE_RADIAL":
            params = [fx, cx, cy, state.k1[g]]
        elif camera_model == "SIMPLE_PINHOLE":
            params = [np.sqrt(fx * fy), cx, cy]
        else:
            params = [fx, fy, cx, cy]
        first = int(np.flatnonzero(state.group == g)[0])
        camera = pycolmap.Camera(
            model=camera_model, width=int(width[first]), height=int(height[first]),
            params=np.asarray(params, np.float64), camera_id=g + 1,
        )  # fmt: skip
        rec.add_camera(camera)
        rig = pycolmap.Rig(rig_id=g + 1)
        rig.add_ref_sensor(camera.sensor_id)
        rec.add_rig(rig)
    order = np.argsort(obs.camera, kind="stable")
    bounds = np.searchsorted(obs.camera[order], np.arange(len(state.cam_from_world) + 1))
    point2d_index = np.zeros(len(obs), np.int64)
    for i, pose in enumerate(state.cam_from_world):
        ident, group = i + 1, int(state.group[i]) + 1
        rows = order[bounds[i] : bounds[i + 1]]
        point2d_index[rows] = np.arange(len(rows))
        frame = pycolmap.Frame(frame_id=ident, rig_id=group)
        frame.rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.ascontiguousarray(pose[:, :3])),
            np.ascontiguousarray(pose[:, 3]),
        )
        keypoints = np.ascontiguousarray(colmap_from_opencv_pixels(obs.xy[rows]))
        image = pycolmap.Image(
            name=f"{ident}", keypoints=keypoints, camera_id=group, image_id=ident
        )
        image.frame_id = ident
        frame.add_data_id(image.data_id)
        rec.add_frame(frame)
        rec.add_image(image)
    by_point = np.argsort(obs.point, kind="stable")
    pbounds = np.searchsorted(obs.point[by_point], np.arange(len(state.points) + 1))
    point_ids = []
    for p, xyz in enumerate(state.points):
        track = pycolmap.Track()
        for o in by_point[pbounds[p] : pbounds[p + 1]].tolist():
            track.add_element(int(obs.camera[o]) + 1, int(point2d_index[o]))
        point_ids.append(int(rec.add_point3D(np.asarray(xyz, np.float64), track)))
    return rec, point_ids


def read_ba_reconstruction(
    rec: pycolmap.Reconstruction, state: CameraState, point_ids: list[int], camera_model: str
) -> CameraState:
    """The state of a reconstruction built by :func:`build_ba_reconstruction`."""
    pose = np.stack(
        [np.asarray(rec.images[i + 1].cam_from_world().matrix()) for i in range(len(state.group))]
    )
    focal, principal, k1 = state.focal.copy(), state.principal.copy(), state.k1.copy()
    for g in range(state.num_groups):
        K, distortion = K_from_colmap_params(camera_model, rec.cameras[g + 1].params)
        focal[g] = K[0, 0], K[1, 1]
        principal[g] = K[:2, 2]
        if camera_model == "SIMPLE_RADIAL":
            k1[g] = distortion[0]
    points = np.stack([np.asarray(rec.points3D[i].xyz, np.float64) for i in point_ids])
    return CameraState(pose, state.group.copy(), focal, principal, k1, points.reshape(-1, 3))


def _errors(state: CameraState, obs: Observations) -> np.ndarray:
    return reprojection_errors(
        state.cam_from_world, state.K(), state.camera_k1(), state.points,
        obs.camera, obs.point, obs.xy,
    )  # fmt: skip


def _row(iteration: int, state: CameraState, obs: Observations, options: BAOptions) -> dict:
    e = _errors(state, obs)
    return {
        "iteration": iteration, "loss": objective(e, obs.weight, options), "learning_rate": None,
        "mean_error": float(np.mean(e)), "median_error": float(np.median(e)),
    }  # fmt: skip


def solve_ceres(
    state: CameraState,
    obs: Observations,
    options: BAOptions,
    width: np.ndarray,
    height: np.ndarray,
    *,
    fixed_intrinsics: bool = False,
) -> SolveOutput:
    """Run pycolmap's bundle adjustment on a (sub)problem.

    Args:
        state: the initial state (world frame); every camera and point has observations.
        obs: the kept observations (their weights are ignored).
        options: loss, refinement flags, ``iterations`` (most LM iterations).
        width, height: [N] image sizes of the cameras.
        fixed_intrinsics: refine no intrinsic parameter.
    """
    import pycolmap

    from merg3r_flow.errors import InputError

    model = ceres_camera_model(options, fixed_intrinsics)
    rec, point_ids = build_ba_reconstruction(state, obs, model, width, height)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.refine_focal_length = options.refine_focal and not fixed_intrinsics
    ba.refine_principal_point = options.refine_principal_point and not fixed_intrinsics
    ba.refine_extra_params = (
        options.refine_distortion
        and options.camera_model == "SIMPLE_RADIAL"
        and not fixed_intrinsics
    )
    loss_name = CERES_LOSS[options.loss]
    ba.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss_name)
    ba.ceres.loss_function_scale = options.loss_scale
    solver = ba.ceres.solver_options
    solver.max_num_iterations = options.max_iterations
    solver.function_tolerance = 1e-6
    config = pycolmap.BundleAdjustmentConfig()
    for i in range(len(state.group)):
        config.add_image(i + 1)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    start = _row(0, state, obs, options)
    t0 = time.perf_counter()
    summary = pycolmap.create_default_bundle_adjuster(ba, config, rec).solve()
    solve_s = time.perf_counter() - t0
    ceres = summary.ceres_summary
    if not summary.is_solution_usable():
        raise InputError(f"pycolmap bundle adjustment failed: {ceres.message}")
    out = read_ba_reconstruction(rec, state, point_ids, model)
    iterations = int(ceres.num_successful_steps + ceres.num_unsuccessful_steps)
    return SolveOutput(
        state=out,
        history=[start, _row(iterations, out, obs, options)],
        iterations=iterations,
        device="cpu",
        info={
            "ceres_loss": loss_name, "ceres_termination": str(ceres.message),
            "ceres_solve_s": round(solve_s, 4),
            "ceres_initial_cost": float(ceres.initial_cost),
            "ceres_final_cost": float(ceres.final_cost),
        },
    )  # fmt: skip
