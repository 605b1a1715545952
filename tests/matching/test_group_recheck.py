"""Groups of aligned cameras that agree through the tracks, and the second alignment between
them (:func:`merg3r_flow.tracks.groups.recheck_groups`): on a hand-made orbit with exact
geometry (a subset folded in part, and the next one placed by the fold, are one group moved as
a whole; a right scene is left as it was), and through ``merg3r run`` on a synthetic room whose
simulated subset folds its last views."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.geometry.rotations import rotation_angle
from merg3r_flow.tracks import LocaliseOptions
from merg3r_flow.tracks.groups import GroupCheckOptions, cross_pairs, recheck_groups
from merg3r_flow.tracks.recheck import recheck_aligned
from tests.matching.orbit import images_of, observations, orbit, rotated_about_origin
from tests.matching.workspace import auc30, cli, rerun_track_with

#: primary subset of the 14 orbit cameras: 0-3, 4-9 and 10-13
PRIMARY = np.array([0] * 4 + [1] * 6 + [2] * 4)


def _scene(folded: tuple[int, ...]):
    """The orbit with the cameras ``folded`` turned by 180 degrees about the vertical through
    the object, together with their points (their depth is their own subset's: unchanged)."""
    cams, X = orbit(14, 200, seed=3)
    graph, xy, z, conf = observations(cams, X)
    images = images_of(cams)
    images.primary_subset[:] = PRIMARY
    for i in folded:
        images.cam_from_world[i] = rotated_about_origin(cams[i], 180.0)
    return cams, graph, xy, z, conf, images


def test_cross_pairs_pairs_observations_of_one_track_in_different_units() -> None:
    track = np.array([0, 0, 0, 1, 1, 2])
    unit = np.array([0, 1, 1, 0, 0, 2])
    usable = np.array([True, True, True, True, True, True])
    a, b = cross_pairs(track, unit, usable)
    assert sorted(zip(a.tolist(), b.tolist(), strict=True)) == [(0, 1), (0, 2)]
    a, b = cross_pairs(track, unit, usable, reach=1)
    assert sorted(zip(a.tolist(), b.tolist(), strict=True)) == [(0, 1)]
    usable[0] = False
    assert cross_pairs(track, unit, usable)[0].size == 0


def test_a_stretch_placed_by_a_folded_neighbour_is_one_group_moved_as_a_whole() -> None:
    # subset 1's own mapping folded its views 8 and 9; align placed subset 2 by them
    cams, graph, xy, z, conf, images = _scene(folded=(8, 9, 10, 11, 12, 13))
    out = recheck_groups(graph, xy, z, conf, images, GroupCheckOptions())
    rows = {r["group_id"]: r for r in out.rows}
    assert len(rows) == 2 and set(out.moved) == {1}
    # the reference is the larger side (0-7); the folded part of subset 1 moves with subset 2
    assert rows[0]["reference"] and rows[0]["images"] == 8 and rows[0]["subsets"] == [0, 1]
    assert rows[1]["images"] == 6 and rows[1]["subsets"] == [1, 2] and rows[1]["moved"]
    n = rows[1]["correspondences"]  # points near the fold's axis agree either way
    assert rows[1]["agreed"] < 0.1 * n and rows[1]["agreed_moved"] == n
    s, R, _t = out.moved[1]
    assert abs(s - 1.0) < 1e-9 and abs(np.degrees(rotation_angle(R)) - 180.0) < 1e-6
    assert abs(rows[1]["rotation_deg"] - 180.0) < 1e-6 and rows[1]["reason"] is None
    np.testing.assert_allclose(out.images.cam_from_world, cams, atol=1e-8)
    assert set(out.camera_rows) == set(range(8, 14))
    assert all(r["registered"] and r["corrected_group"] == 1 for r in out.camera_rows.values())
    np.testing.assert_allclose(out.z, z)
    # nothing is left for the per-camera re-check
    assert recheck_aligned(graph, xy, out.z, conf, out.images, LocaliseOptions()).rows == {}


def test_the_larger_side_of_a_fold_is_the_reference() -> None:
    cams, graph, xy, z, conf, images = _scene(folded=tuple(range(4, 14)))
    out = recheck_groups(graph, xy, z, conf, images, GroupCheckOptions())
    assert set(out.moved) == {1}
    assert {r["group_id"]: r["images"] for r in out.rows} == {0: 10, 1: 4}
    np.testing.assert_allclose(out.images.cam_from_world[4:], images.cam_from_world[4:])
    # subset 0 joins the folded world: the whole orbit is then one similarity off the truth
    for i in range(4):
        np.testing.assert_allclose(
            out.images.cam_from_world[i], rotated_about_origin(cams[i], 180.0), atol=1e-8
        )


def test_a_scaled_and_shifted_subset_is_moved_with_its_depths() -> None:
    from merg3r_flow.geometry.sim3 import invert_sim3, transform_poses

    cams, graph, xy, z, conf, images = _scene(folded=())
    wrong = (1.5, np.eye(3), np.array([0.5, 0.0, 0.0]))  # subset 2 placed 1.5x too large
    rows2 = PRIMARY == 2
    images.cam_from_world[rows2] = transform_poses(cams[rows2], wrong)
    on2 = rows2[graph.image]
    z = z.copy()
    z[on2] *= 1.5
    out = recheck_groups(graph, xy, z, conf, images, GroupCheckOptions())
    assert set(out.moved) == {1} and out.rows[1]["subsets"] == [2]
    assert abs(out.moved[1][0] - invert_sim3(wrong)[0]) < 1e-6
    np.testing.assert_allclose(out.images.cam_from_world[rows2], cams[rows2], atol=1e-6)
    np.testing.assert_allclose(out.z[on2], z[on2] / 1.5)
    np.testing.assert_array_equal(out.z[~on2], z[~on2])
    # an image align left out (13) keeps its observations' depth as it was
    from dataclasses import replace

    keep = np.arange(13)
    fewer = replace(
        images, image_ids=images.image_ids[keep], cam_from_world=images.cam_from_world[keep],
        K=images.K[keep], width=images.width[keep], height=images.height[keep],
        primary_subset=images.primary_subset[keep],
    )  # fmt: skip
    out = recheck_groups(graph, xy, z, conf, fewer, GroupCheckOptions())
    assert set(out.moved) == {1}
    lost = graph.image == 13
    np.testing.assert_array_equal(out.z[lost], z[lost])
    np.testing.assert_allclose(out.z[on2 & ~lost], z[on2 & ~lost] / 1.5)


def test_a_right_scene_and_small_disagreements_are_left_as_they_are() -> None:
    cams, graph, xy, z, conf, images = _scene(folded=())
    out = recheck_groups(graph, xy, z, conf, images, GroupCheckOptions())
    assert out.moved == {} and out.camera_rows == {}
    np.testing.assert_array_equal(out.images.cam_from_world, images.cam_from_world)
    assert len(out.rows) == 1 and out.rows[0]["reference"] and out.rows[0]["images"] == 14
    # a stretch off by 3 degrees about the object agrees within inlier_rel: one group, unmoved
    for i in range(10, 14):
        images.cam_from_world[i] = rotated_about_origin(cams[i], 3.0)
    out = recheck_groups(graph, xy, z, conf, images, GroupCheckOptions())
    assert out.moved == {} and len(out.rows) == 1
    np.testing.assert_array_equal(out.images.cam_from_world, images.cam_from_world)
    # with a tighter tolerance it is a group of its own, but under min_rotation_deg: not moved
    tight = GroupCheckOptions(inlier_rel=0.005)
    out = recheck_groups(graph, xy, z, conf, images, tight)
    assert out.moved == {} and len(out.rows) == 2
    assert "min_rotation_deg" in out.rows[1]["reason"] and not out.rows[1]["joined"]
    np.testing.assert_array_equal(out.images.cam_from_world, images.cam_from_world)
    # a single misplaced image is left to the per-camera re-check
    images.cam_from_world[10:] = cams[10:]
    images.cam_from_world[5] = rotated_about_origin(cams[5], 40.0)
    out = recheck_groups(graph, xy, z, conf, images, GroupCheckOptions())
    assert out.moved == {} and "min_group_images" in out.rows[1]["reason"]
    # nothing at all when the check is off
    off = GroupCheckOptions(enabled=False)
    assert recheck_groups(graph, xy, z, conf, images, off).rows == []


@pytest.fixture(scope="module")
def folded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A room orbit in contiguous subsets whose second subset folds its last views by 180
    degrees (the simulated backend's ``fold_subsets``): align places the third subset by the
    frames it shares with the folded stretch."""
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("subset_recheck")
    data = root / "data"
    generate(
        SynthOptions(scene="room", num_frames=36, width=160, height=120, texture_size=128, seed=4),
        data,
    )
    w = root / "w"
    w.mkdir()
    (w / "merg3r.yaml").write_text(json.dumps({
        "infer-subset": {"backend": "simulated",
                         "backend_options": {"fold_subsets": [1], "fold_fraction": 0.4}},
        "embed": {"features": "sift"}, "export": {"dense": False},
        "partition": {"subset_size": 14, "strategy": "sliding"},
    }))  # fmt: skip
    assert cli("run", data / "images", "-w", w) == 0
    return data, w


def test_track_moves_the_cameras_that_align_placed_by_a_folded_neighbour(
    folded: tuple[Path, Path], tmp_path: Path
) -> None:
    import pyarrow.parquet as pq

    data, w = folded
    groups = pq.read_table(w / "track" / "groups.parquet").to_pylist()
    moved = [r for r in groups if r["moved"]]
    assert len(moved) == 1, groups
    assert abs(moved[0]["rotation_deg"] - 180.0) < 10.0
    cams = pq.read_table(w / "track" / "cameras.parquet").to_pylist()
    assert {r["image_id"] for r in cams if r["corrected_group"] == moved[0]["group_id"]}
    summary = json.loads((w / "track" / "manifest.json").read_text())["summary"]
    assert summary["moved_groups"] == 1
    auc = auc30(w, data)
    assert auc > 95.0, auc

    # without the subset check, the third subset stays turned by 180 degrees
    off = rerun_track_with(w, tmp_path / "w", {"groups": {"enabled": False}})
    assert pq.read_table(off / "track" / "groups.parquet").num_rows == 0
    assert auc30(off, data) < auc - 10.0


def test_every_reason_a_group_is_not_moved() -> None:
    cams, graph, xy, z, conf, images = _scene(folded=(8, 9, 10, 11, 12, 13))

    def reason(**options: object) -> str:
        out = recheck_groups(graph, xy, z, conf, images, GroupCheckOptions(**options))
        assert out.moved == {} and not out.rows[1]["joined"]
        np.testing.assert_array_equal(out.images.cam_from_world, images.cam_from_world)
        return out.rows[1]["reason"]

    assert "min_gain" in reason(min_gain=1e6)
    assert "fewer than min_agreeing" in reason(min_agreeing=10**7)
    assert "min_group_images" in reason(min_group_images=7)
    # with no pair judged (min_pair), every image is a group of its own; those of the right
    # part agree with the reference (image 0) as they are, the folded ones are moved one by one
    out = recheck_groups(
        graph, xy, z, conf, images, GroupCheckOptions(min_pair=10**6, min_group_images=1)
    )
    assert len(out.rows) == 14
    kept = [r for r in out.rows[1:] if r["joined"] and not r["moved"]]
    assert len(kept) == 7 and all("as it is" in r["reason"] for r in kept)
    assert len(out.moved) == 6
    np.testing.assert_allclose(out.images.cam_from_world, cams, atol=1e-8)


def test_chunked_agreement_equals_the_whole(monkeypatch: pytest.MonkeyPatch) -> None:
    # agree_pairs compares AGREE_CHUNK pairs at a time (memory), with the same answer as
    # agree_3d on the gathered points, with and without a Sim(3) moving the first points
    from merg3r_flow.geometry.sim3 import apply_sim3
    from merg3r_flow.tracks import groups

    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 3)) + np.array([0.0, 0.0, 5.0])
    z = X[:, 2].copy()
    first, second = rng.integers(0, 500, 2000), rng.integers(0, 500, 2000)
    X[second[:1000]] = X[first[:1000]] + 0.01 * rng.normal(size=(1000, 3))
    sim = (1.2, np.eye(3), np.array([0.1, 0.0, 0.0]))
    whole = groups.agree_3d(X[first], X[second], z[first], z[second], 0.1)
    moved = groups.agree_3d(apply_sim3(sim, X[first]), X[second], 1.2 * z[first], z[second], 0.1)
    assert 0 < whole.sum() < whole.size and moved.sum() != whole.sum()
    monkeypatch.setattr(groups, "AGREE_CHUNK", 7)
    assert np.array_equal(groups.agree_pairs(X, z, first, second, 0.1), whole)
    assert np.array_equal(groups.agree_pairs(X, z, first, second, 0.1, first_from=sim), moved)


def test_camera_pair_counts_dense_or_sorted_give_the_same_groups(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # camera_groups counts correspondences per camera pair in dense arrays up to
    # DENSE_PAIR_KEYS camera pairs, by sorting above: both must group alike
    from merg3r_flow.tracks import groups

    rng = np.random.default_rng(2)
    n_cams, n_obs = 12, 4000
    cam = rng.integers(0, n_cams, n_obs)
    first, second = rng.integers(0, n_obs, 30000), rng.integers(0, n_obs, 30000)
    keep = cam[first] < cam[second]
    first, second = first[keep], second[keep]
    side = cam < 5  # cameras 0-4 agree among themselves and 5-11 among themselves
    agree = side[first] == side[second]
    opts = GroupCheckOptions()
    dense = groups.camera_groups(first, second, cam, agree, n_cams, opts)
    monkeypatch.setattr(groups, "DENSE_PAIR_KEYS", 0)
    sorted_ = groups.camera_groups(first, second, cam, agree, n_cams, opts)
    assert np.array_equal(dense, sorted_)
    assert len(set(dense[:5].tolist())) == 1 and len(set(dense[5:].tolist())) == 1
    assert dense[0] != dense[5]
