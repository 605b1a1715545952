"""Point-cloud accuracy / completion / normal consistency on analytic clouds, and ICP."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from merg3r_flow.eval.evaluate import EvalOptions, evaluate
from merg3r_flow.eval.pointcloud_metrics import (
    estimate_normals,
    icp_point_to_point,
    pointcloud_metrics,
)
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.geometry.sim3 import apply_sim3, transform_camera_set
from merg3r_flow.io.reference import Reference


def grid(n: int = 21, spacing: float = 0.1) -> np.ndarray:
    """[n*n, 3] points of a square grid in the plane z = 0."""
    u = np.arange(n) * spacing
    x, y = np.meshgrid(u, u, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def bumpy_surface(n: int = 40) -> np.ndarray:
    u = np.linspace(-1, 1, n)
    x, y = np.meshgrid(u, u, indexing="ij")
    z = 0.3 * np.sin(3 * x) * np.cos(2 * y) + 0.2 * x * y
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def test_shifted_plane_has_known_distances() -> None:
    ref = grid()
    pred = ref + np.array([0.0, 0.0, 0.03])
    up = np.tile([0.0, 0.0, 1.0], (len(ref), 1))
    m = pointcloud_metrics(pred, ref, up, -up)  # the sign of normals does not matter
    assert m.accuracy_mean == pytest.approx(0.03)
    assert m.accuracy_median == pytest.approx(0.03)
    assert m.completion_mean == pytest.approx(0.03)
    assert m.normal_consistency_mean == pytest.approx(1.0)


def test_partial_prediction_completion() -> None:
    ref = grid(n=11, spacing=0.1)  # x in 0..1
    keep = ref[:, 0] <= 0.5 + 1e-9
    m = pointcloud_metrics(ref[keep], ref)
    assert m.accuracy_mean == pytest.approx(0.0)
    # Columns x = 0.6 .. 1.0 are 0.1 .. 0.5 away from the kept x = 0.5 column.
    expected = np.sum(np.arange(1, 6) * 0.1 * 11) / len(ref)
    assert m.completion_mean == pytest.approx(expected)
    assert m.completion_median == pytest.approx(0.0)
    assert m.normal_consistency_mean is None


def test_tilted_normals_give_cosine_consistency() -> None:
    ref = grid()
    up = np.tile([0.0, 0.0, 1.0], (len(ref), 1))
    tilt = Rotation.from_euler("x", 25, degrees=True).as_matrix()
    m = pointcloud_metrics(ref, ref, up @ tilt.T, up)
    assert m.normal_consistency_mean == pytest.approx(np.cos(np.radians(25)))
    assert m.normal_consistency_median == pytest.approx(np.cos(np.radians(25)))


def test_pca_normals_of_a_plane() -> None:
    R = Rotation.from_euler("xyz", [20, 30, 40], degrees=True).as_matrix()
    pts = grid() @ R.T
    n = estimate_normals(pts, k=10)
    np.testing.assert_allclose(np.abs(n @ R[:, 2]), 1.0, atol=1e-9)


def test_icp_recovers_a_small_rigid_offset() -> None:
    ref = bumpy_surface()
    truth = (
        1.0,
        Rotation.from_euler("xyz", [2, -1.5, 3], degrees=True).as_matrix(),
        np.array([0.03, -0.02, 0.04]),
    )
    moved = apply_sim3(truth, ref)
    s, R, t = icp_point_to_point(moved, ref, max_distance=0.2, max_iterations=100)
    back = apply_sim3((s, R, t), moved)
    assert s == 1.0
    np.testing.assert_allclose(back, ref, atol=1e-6)


def test_evaluate_points_with_and_without_icp() -> None:
    ref_pts = bumpy_surface(30)
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(5):
        R = Rotation.from_euler("xyz", rng.uniform(-10, 10, 3), degrees=True).as_matrix()
        poses.append(
            np.concatenate([R, (rng.normal(size=3) + np.array([0.0, 0.0, 4.0]))[:, None]], axis=1)
        )
    cams = CameraSet(
        [f"{i}.png" for i in range(5)],
        np.asarray(poses),
        np.tile(np.eye(3), (5, 1, 1)),
        [8] * 5,
        [8] * 5,
    )
    sim = (2.0, Rotation.from_euler("z", 30, degrees=True).as_matrix(), np.array([1.0, 2.0, 3.0]))
    pred_cams = transform_camera_set(cams, sim)
    # Prediction points: the truth in the prediction frame, with a small residual offset.
    pred_pts = apply_sim3(sim, ref_pts + np.array([0.02, 0.0, 0.01]))
    reference = Reference(cameras=cams, points=ref_pts)
    plain = evaluate(reference, pred_cams, pred_points=pred_pts)
    refined = evaluate(
        reference,
        pred_cams,
        pred_points=pred_pts,
        options=EvalOptions(icp=True, icp_max_distance=0.2),
    )
    assert plain.points.accuracy_mean > 5e-3
    assert refined.icp_used
    assert refined.points.accuracy_mean < 1e-5
    assert refined.points.completion_mean < 1e-5
    assert refined.points.normal_consistency_mean == pytest.approx(1.0, abs=1e-6)
