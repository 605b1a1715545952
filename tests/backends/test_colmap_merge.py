"""Joining a subset's split models through matched triangulated keypoints (colmap_merge)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.backends.colmap_convert import SparseModel
from merg3r_flow.backends.colmap_merge import (
    MergeOptions,
    correspondences,
    join,
    merge_models,
    typical_distance,
)
from merg3r_flow.geometry.rotations import so3_exp
from merg3r_flow.geometry.sim3 import apply_sim3, invert_sim3, transform_poses

pycolmap = pytest.importorskip("pycolmap")

T = 8  # subset positions


def _scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """[T, 3, 4] cameras on a ring looking at the origin, and [P, 3] points near it."""
    rng = np.random.default_rng(seed)
    cams = []
    for k in range(T):
        a = 2 * np.pi * k / T
        centre = np.array([4 * np.cos(a), 0.3 * np.sin(3 * a), 4 * np.sin(a)])
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(np.concatenate([R, (-R @ centre)[:, None]], axis=1))
    return np.stack(cams), rng.uniform(-1, 1, (400, 3))


def _model(
    cams: np.ndarray, points: np.ndarray, frames: list[int], world_from_model: tuple
) -> SparseModel:
    """The frames' cameras and every point, all seen by each frame, expressed in a model frame
    (``world_from_model`` maps model points to world ones); keypoint k of a frame is point k."""
    model_from_world = invert_sim3(world_from_model)
    reg = np.zeros(T, bool)
    reg[frames] = True
    cam_from_world = np.full((T, 3, 4), np.nan)
    cam_from_world[reg] = transform_poses(cams[reg], model_from_world)
    K = np.full((T, 3, 3), np.nan)
    K[reg] = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    p = len(points)
    return SparseModel(
        registered=reg,
        cam_from_world=cam_from_world,
        K_sfm=K,
        k1=np.where(reg, 0.01, np.nan),
        points=apply_sim3(model_from_world, points),
        point_conf=np.full(p, 0.9),
        obs_frame=np.repeat(np.asarray(frames, np.int64), p),
        obs_point=np.tile(np.arange(p), len(frames)),
        obs_keypoint=np.tile(np.arange(p), len(frames)),
        mean_reprojection_error=0.5,
    )


def _matches(pairs: list[tuple[int, int]], n: int) -> dict[tuple[int, int], np.ndarray]:
    """Keypoint k of i matched to keypoint k of j, for the first n keypoints."""
    return {(i, j): np.stack([np.arange(n), np.arange(n)], axis=1) for i, j in pairs}


def _pose_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max())


def test_a_split_model_is_joined_in_the_largest_ones_frame() -> None:
    cams, points = _scene()
    identity = (1.0, np.eye(3), np.zeros(3))
    other = (2.5, so3_exp(np.array([0.3, -1.2, 0.5])), np.array([3.0, -1.0, 7.0]))
    a = _model(cams, points, [0, 1, 2, 3, 4], identity)
    b = _model(cams, points, [5, 6, 7], other)
    matches = _matches([(4, 5), (0, 7), (5, 6)], 200)  # (5, 6) is inside b: no correspondence
    X_a, X_b = correspondences(a, b, matches)
    assert len(X_a) == 200  # (4, 5) and (0, 7) join the same 200 point pairs: counted once
    np.testing.assert_allclose(apply_sim3(other, X_b), X_a, atol=1e-9)

    joined, records = merge_models(pycolmap, [b, a], matches, MergeOptions())
    assert [r.merged for r in records] == [True, True]
    assert records[1].correspondences == 0 and records[0].inliers == 200
    assert joined.registered.all()
    for k in range(T):  # every pose in a's (= the world's) frame
        assert _pose_error(joined.cam_from_world[k], cams[k]) < 1e-6
    assert len(joined.points) == 800 and len(joined.obs_point) == len(a.obs_point) * 8 // 5
    np.testing.assert_allclose(joined.points[400:], points, atol=1e-6)
    assert joined.k1[5] == pytest.approx(0.01)


def test_too_few_or_inconsistent_correspondences_leave_the_model_out() -> None:
    cams, points = _scene(1)
    identity = (1.0, np.eye(3), np.zeros(3))
    other = (0.5, so3_exp(np.array([1.0, 0.2, 0.0])), np.array([0.0, 2.0, 0.0]))
    a = _model(cams, points, [0, 1, 2, 3], identity)
    b = _model(cams, points, [4, 5, 6, 7], other)
    few = _matches([(3, 4)], 20)
    joined, records = merge_models(pycolmap, [a, b], few, MergeOptions(min_inliers=30))
    assert not records[1].merged and records[1].correspondences == 20
    assert joined.registered.sum() == 4 and len(joined.points) == 400

    rng = np.random.default_rng(0)  # matches to random keypoints: no Sim(3) explains them
    wrong = {(3, 4): np.stack([np.arange(300), rng.permutation(400)[:300]], axis=1)}
    joined, records = merge_models(pycolmap, [a, b], wrong, MergeOptions())
    assert not records[1].merged and records[1].correspondences == 300
    assert records[1].inliers < 0.5 * 300

    off = MergeOptions(enabled=False)
    joined, records = merge_models(pycolmap, [a, b], _matches([(3, 4)], 300), off)
    assert not records[1].merged and joined.registered.sum() == 4


def test_three_models_join_in_turn_and_the_unit_is_the_joined_models() -> None:
    cams, points = _scene(2)
    frames = [(1.0, np.eye(3), np.zeros(3))]
    frames += [(s, so3_exp(np.array([0.0, s, 0.0])), np.array([s, 0.0, 0.0])) for s in (3.0, 0.2)]
    a = _model(cams, points, [0, 1, 2], frames[0])
    b = _model(cams, points, [3, 4, 5], frames[1])
    c = _model(cams, points, [6, 7], frames[2])
    # c only connects through b: it can join once b has
    joined, records = merge_models(
        pycolmap, [c, a, b], _matches([(2, 3), (5, 6)], 100), MergeOptions()
    )
    assert all(r.merged for r in records)
    for k in range(T):
        assert _pose_error(joined.cam_from_world[k], cams[k]) < 1e-6
    assert typical_distance(a) == pytest.approx(typical_distance(joined), rel=0.2)


def test_an_image_registered_in_both_models_links_them_and_keeps_the_first_pose() -> None:
    """COLMAP may register an image of an earlier model in a later one: its keypoints that both
    triangulated correspond, with no match needed; the joined model keeps a's pose there."""
    cams, points = _scene(3)
    identity = (1.0, np.eye(3), np.zeros(3))
    other = (1.7, so3_exp(np.array([0.0, 0.0, 2.0])), np.array([1.0, 1.0, 1.0]))
    a = _model(cams, points, [0, 1, 2, 3, 4], identity)
    b = _model(cams, points, [4, 5, 6, 7], other)
    X_a, X_b = correspondences(a, b, {})
    assert len(X_a) == 400
    np.testing.assert_allclose(apply_sim3(other, X_b), X_a, atol=1e-9)
    joined, records = merge_models(pycolmap, [a, b], {}, MergeOptions())
    assert records[1].merged and joined.registered.all()
    np.testing.assert_array_equal(joined.cam_from_world[4], a.cam_from_world[4])
    for k in range(T):
        assert _pose_error(joined.cam_from_world[k], cams[k]) < 1e-6
    assert len(joined.obs_point) == 9 * 400
    assert join(a, b, identity).registered.sum() == T


def test_database_images_reads_back_what_was_written(tmp_path: Path) -> None:
    """The ids by name that the merge reads from a database COLMAP filled itself (features:
    sift), checked on one the feature import wrote."""
    from merg3r_flow.backends.colmap_db import database_images, write_feature_database
    from tests.backends.tiny import random_features

    feats = random_features(3)
    db = tmp_path / "database.db"
    written = write_feature_database(pycolmap, db, feats, "SIMPLE_RADIAL", False, True)
    names = written.names[::-1]
    read = database_images(pycolmap, db, names)
    assert read.names == names
    np.testing.assert_array_equal(read.image_ids, written.image_ids[::-1])
    np.testing.assert_array_equal(read.camera_ids, written.camera_ids[::-1])
    with pytest.raises(ValueError, match="not in"):
        database_images(pycolmap, db, ["missing.png"])


def test_max_error_is_relative_to_the_joined_models_distances() -> None:
    """Correspondences 1% of the scene off: inliers at the default 2%, none at 0.1%."""
    cams, points = _scene(4)
    identity = (1.0, np.eye(3), np.zeros(3))
    a = _model(cams, points, [0, 1, 2, 3, 4], identity)
    b = _model(cams, points, [5, 6, 7], identity)
    unit = typical_distance(a)
    noise = np.random.default_rng(1).normal(size=b.points.shape)
    b = replace(b, points=b.points + 0.01 * unit * noise / np.linalg.norm(noise, axis=1)[:, None])
    matches = _matches([(4, 5)], 300)
    _, records = merge_models(pycolmap, [a, b], matches, MergeOptions())
    assert records[1].merged and records[1].inliers >= 0.9 * 300
    _, records = merge_models(pycolmap, [a, b], matches, MergeOptions(max_error=0.001))
    assert not records[1].merged


def test_the_merge_line_says_what_joined_and_what_was_left() -> None:
    from merg3r_flow.backends.colmap_merge import MergeRecord
    from merg3r_flow.backends.colmap_sfm import describe_merge

    records = [
        MergeRecord(15, 0, 0, True),
        MergeRecord(4, 23, 23, True),
        MergeRecord(3, 2, 0, False),
    ]
    line = describe_merge("incremental", records, True)
    assert line.startswith("incremental mapping built 3 models (15, 4, 3 images): ")
    assert "1 joined to the largest (23/23" in line and "1 left out (0/2" in line
    off = describe_merge("global", records[:1] + records[2:], False)
    assert off.endswith("the largest kept (merge.enabled: false)")
