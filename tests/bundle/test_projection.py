"""The bundle adjustment's camera model against the project's and COLMAP's conventions."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.bundle.params import BAParameters, Observations
from merg3r_flow.bundle.problem import CameraState
from merg3r_flow.bundle.projection import project, reprojection_errors
from merg3r_flow.bundle.synthetic import synthetic_problem
from merg3r_flow.matching.verify import project as verify_project


def _scene(k1: float = 0.0):
    syn = synthetic_problem(6, 200, k1=k1, seed=3, noise_px=0.0)
    return syn, syn.problem


def test_pinhole_matches_verify_project() -> None:
    _, p = _scene()
    K = np.array([[510.0, 0, 318.2], [0, 490.0, 241.7], [0, 0, 1]])
    for i in range(p.num_cameras):
        sel = p.obs_camera == i
        X = p.points[p.obs_point[sel]]
        x_cam = X @ p.cam_from_world[i, :, :3].T + p.cam_from_world[i, :, 3]
        uv, z = project(x_cam, K)
        ref, zr = verify_project(X, p.cam_from_world[i], K)
        np.testing.assert_allclose(uv, ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(z, zr)


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_RADIAL"])
def test_projection_matches_colmap_img_from_cam(model: str) -> None:
    import pycolmap

    rng = np.random.default_rng(0)
    x_cam = np.concatenate([rng.uniform(-1, 1, (50, 2)), rng.uniform(1, 4, (50, 1))], axis=1)
    fx, fy, cx, cy, k1 = 520.0, 505.0, 320.3, 239.6, -0.08  # OpenCV centres
    if model == "PINHOLE":
        cam = pycolmap.Camera(model=model, width=640, height=480,
                              params=[fx, fy, cx + 0.5, cy + 0.5])  # fmt: skip
        K, k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), 0.0
    else:
        cam = pycolmap.Camera(model=model, width=640, height=480,
                              params=[fx, cx + 0.5, cy + 0.5, k1])  # fmt: skip
        K, k = np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1]]), k1
    colmap = np.asarray(cam.img_from_cam(x_cam)) - 0.5  # COLMAP centres -> OpenCV centres
    uv, _ = project(x_cam, K, k)
    np.testing.assert_allclose(uv, colmap, atol=1e-9)


def test_points_behind_and_without_camera() -> None:
    P = np.array([[[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]])
    K = np.array([[[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]])
    pts = np.array([[0.0, 0, 2], [0.0, 0, -1], [0.1, 0, 1]])
    err = reprojection_errors(P, K, np.zeros(1), pts, np.array([0, 0, -1, 0]),
                              np.array([0, 1, 0, 2]), np.array([[50, 53], [0, 0], [0, 0],
                                                                [60, 50]]))  # fmt: skip
    assert err[0] == pytest.approx(3.0) and np.isinf(err[1]) and np.isnan(err[2])
    assert err[3] == pytest.approx(0.0)


@pytest.mark.parametrize("radial", [False, True])
def test_torch_residuals_match_numpy_errors(radial: bool) -> None:
    """The solver's normalised, delta-parameterised residuals are the float64 pixel errors."""
    import torch

    _, p = _scene(k1=0.05 if radial else 0.0)
    n = p.num_cameras
    focal = np.stack([p.K[:, 0, 0], p.K[:, 0, 0] if radial else p.K[:, 1, 1] * 1.01], 1)
    principal = p.K[:, :2, 2] + np.array([1.5, -2.0])
    k1 = np.full(n, 0.03 if radial else 0.0)
    state = CameraState(p.cam_from_world, np.arange(n), focal, principal, k1, p.points)
    obs = Observations(p.obs_camera, p.obs_point, p.obs_xy, np.ones(p.num_observations))
    params = BAParameters(state, obs, radial, set(), dtype=torch.float64)
    res = params.residuals().detach().numpy()
    ref = reprojection_errors(p.cam_from_world, state.K(), state.camera_k1(), p.points,
                              p.obs_camera, p.obs_point, p.obs_xy)  # fmt: skip
    np.testing.assert_allclose(np.linalg.norm(res, axis=1), ref, atol=1e-8)
    back = params.state()  # zero deltas: the state itself, through the normalisation
    np.testing.assert_allclose(back.cam_from_world, state.cam_from_world, atol=1e-12)
    np.testing.assert_allclose(back.points, state.points, atol=1e-12)
    np.testing.assert_allclose(back.focal, state.focal)
    params32 = BAParameters(state, obs, radial, set())  # float32 compute stays sub-millipixel
    res32 = params32.residuals().detach().numpy()
    assert np.abs(res32 - res).max() < 2e-3


def test_errors_in_blocks_are_the_errors_of_one_block(monkeypatch: pytest.MonkeyPatch) -> None:
    """reprojection_errors works a block of observations at a time (bounded memory on millions
    of them); blocks that do not divide the count, and observations without a camera between
    them, give bitwise the errors of one block."""
    import merg3r_flow.bundle.projection as projection

    p = synthetic_problem(6, 200, seed=2).problem
    cam = p.obs_camera.copy()
    cam[::7] = -1  # some observations have no camera
    args = (p.cam_from_world, p.K, p.k1, p.points, cam, p.obs_point, p.obs_xy)
    whole = reprojection_errors(*args)
    monkeypatch.setattr(projection, "ERROR_BLOCK", 97)
    assert len(cam) > 5 * 97
    blocked = reprojection_errors(*args)
    np.testing.assert_array_equal(blocked, whole)
    assert np.isnan(blocked[::7]).all() and np.isfinite(np.delete(blocked, np.s_[::7])).all()
