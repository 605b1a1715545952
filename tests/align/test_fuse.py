"""Camera conventions under Sim(3) and per-image fusion."""

from __future__ import annotations

import numpy as np

from merg3r_flow.align.fuse import CameraEstimates, FusionOptions, fuse_cameras
from merg3r_flow.align.fuse import subset_cameras_to_world as to_world
from merg3r_flow.align.views import camera_centers
from merg3r_flow.geometry.rotations import relative_rotation_angle, rotation_about_axis
from merg3r_flow.geometry.sim3 import apply_sim3
from tests.align.scene import orbit_cameras, random_sim3


def test_transformed_camera_projects_world_points_identically() -> None:
    rng = np.random.default_rng(0)
    cams = orbit_cameras(4, rng)  # subset frame
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    pts = rng.uniform(-1, 1, size=(50, 3)) + np.array([0.0, 0.0, 4.0])
    sim = random_sim3(rng)  # world_from_subset
    world_cams = to_world(cams, sim)
    pw = apply_sim3(sim, pts)
    for P, Pw in zip(cams, world_cams, strict=True):
        xs = pts @ P[:, :3].T + P[:, 3]
        xw = pw @ Pw[:, :3].T + Pw[:, 3]
        assert np.allclose(xw, sim[0] * xs)  # depth scales by s
        proj_s = (xs @ K.T)[:, :2] / xs[:, 2:]
        proj_w = (xw @ K.T)[:, :2] / xw[:, 2:]
        assert np.allclose(proj_s, proj_w, atol=1e-9)
    assert np.allclose(camera_centers(world_cams), apply_sim3(sim, camera_centers(cams)))


def _estimates(rng):
    base = orbit_cameras(3, rng)
    other = base.copy()
    other[0, :, :3] = rotation_about_axis([0, 1, 0], np.radians(2.0)) @ base[0, :, :3]
    other[0, :, 3] = -other[0, :, :3] @ camera_centers(base[:1])[0]  # same centre
    K = np.tile(np.eye(3), (6, 1, 1))
    K[:3, 0, 0] = 100.0
    K[3:, 0, 0] = 200.0
    return (
        CameraEstimates(
            image_ids=np.array([10, 11, 12, 10, 11, 12]),
            subset_ids=np.array([0, 0, 0, 1, 1, 1]),
            cam_from_world=np.concatenate([base, other]),
            K_original=K,
            score=np.array([1.0, 2.0, 1.0, 3.0, 1.0, 1.0]),
        ),
        base,
        other,
    )


def test_best_mode_picks_the_highest_score_and_records_sources() -> None:
    est, _, other = _estimates(np.random.default_rng(1))
    out = fuse_cameras(est, np.array([10, 11, 12, 13]))
    assert out.registered.tolist() == [True, True, True, False]
    assert out.chosen_subset.tolist() == [1, 0, 0, -1]  # 12: tie -> lowest subset id
    assert out.source_subsets == [(0, 1), (0, 1), (0, 1), ()]
    assert np.array_equal(out.cam_from_world[0], other[0])
    assert np.isnan(out.cam_from_world[3]).all() and np.isnan(out.K_original[3]).all()
    assert abs(out.rotation_spread_deg[0] - 2.0) < 1e-9
    assert out.rotation_spread_deg[1] < 1e-9


def test_average_mode_weights_rotation_and_centre() -> None:
    est, base, _ = _estimates(np.random.default_rng(2))
    out = fuse_cameras(est, np.array([10]), FusionOptions(mode="average"))
    R = out.cam_from_world[0, :, :3]
    # weights 1 : 3 -> the fused rotation lies 3/4 of the way towards subset 1's estimate
    assert abs(np.degrees(relative_rotation_angle(R, base[0, :, :3])) - 1.5) < 1e-3
    assert np.allclose(camera_centers(out.cam_from_world[:1]), camera_centers(base[:1]))
    assert out.K_original[0, 0, 0] == 175.0


def test_empty_estimates_leave_everything_unregistered() -> None:
    out = fuse_cameras(CameraEstimates.concatenate([]), np.array([1, 2]))
    assert not out.registered.any() and out.source_subsets == [(), ()]


def test_suspect_estimates_are_used_only_when_nothing_else_is() -> None:
    est, base, _ = _estimates(np.random.default_rng(3))
    # image 10: subset 1 scores higher but is suspect -> subset 0; image 12: both suspect ->
    # the usual rule (tie -> lowest id), flagged suspect
    flagged = CameraEstimates(
        est.image_ids, est.subset_ids, est.cam_from_world, est.K_original, est.score,
        suspect=np.array([False, False, True, True, False, True]),
    )  # fmt: skip
    out = fuse_cameras(flagged, np.array([10, 11, 12]))
    assert out.chosen_subset.tolist() == [0, 0, 0]
    assert np.array_equal(out.cam_from_world[0], base[0])
    assert out.suspect.tolist() == [False, False, True]
    avg = fuse_cameras(flagged, np.array([10]), FusionOptions(mode="average"))
    assert np.allclose(avg.cam_from_world[0], base[0])  # the suspect estimate is not averaged
    both = CameraEstimates.concatenate([flagged, est])  # a part without flags: none suspect
    assert both.suspect is not None and both.suspect.tolist() == [*flagged.suspect, *[False] * 6]
