"""Re-checking the aligned cameras against the other images' tracks (leave one out):
:func:`merg3r_flow.tracks.recheck.recheck_aligned` on a hand-made orbit with exact geometry, and
the whole path through ``track`` -> ``bundle-adjust`` -> ``export`` on a workspace whose align
misplaced one camera.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.tracks import LocaliseOptions
from merg3r_flow.tracks.recheck import agreeing, recheck_aligned
from tests.conftest import small_room
from tests.matching.orbit import H, K, W, images_of, observations, orbit, rotated_about_origin
from tests.matching.workspace import auc30, cli, rerun_track_with


def test_agreeing_counts_the_correspondences_in_front_within_the_threshold() -> None:
    cams, X = orbit(1, 50)
    x_cam = X @ cams[0, :, :3].T + cams[0, :, 3]
    uv = x_cam @ K.T
    xy = uv[:, :2] / uv[:, 2:]
    xy[:10] += 20.0  # 10 far off
    assert agreeing(cams[0], K, xy, X, 8.0).sum() == 40
    behind = cams[0].copy()
    behind[:, :3] *= -1  # every point behind the camera
    assert agreeing(behind, K, xy, X, 8.0).sum() == 0


def test_recheck_keeps_good_cameras_relocalises_a_misplaced_one_and_drops_a_wrong_one() -> None:
    cams, X = orbit()
    graph, xy, z, conf = observations(cams, X)
    images = images_of(cams)
    images.cam_from_world[2] = rotated_about_origin(cams[2], 40.0)  # seated 40 deg off
    # image 5: its subset placed it 60 deg off and its keypoints match nothing the others see
    images.cam_from_world[5] = rotated_about_origin(cams[5], 60.0)
    rng = np.random.default_rng(1)
    on5 = graph.image == 5
    xy[on5] = rng.uniform([0, 0], [W, H], (int(on5.sum()), 2))

    out = recheck_aligned(graph, xy, z, conf, images, LocaliseOptions())
    assert out.checked == 8
    assert set(out.rows) == {2, 5}
    moved = out.rows[2]
    assert moved["registered"] and moved["aligned"] and moved["reason"] is None
    assert moved["agreed"] < 0.5 * moved["correspondences"] <= moved["inliers"]
    k2 = int(np.flatnonzero(out.images.image_ids == 2)[0])
    pose = out.images.cam_from_world[k2]
    np.testing.assert_allclose(pose, cams[2], atol=1e-4)
    assert out.images.primary_subset[k2] == -1  # its subset's depth no longer used
    dropped = out.rows[5]
    assert not dropped["registered"] and dropped["cam_from_world"] is None
    assert "agrees with" in dropped["reason"] and "recheck_min_ratio" in dropped["reason"]
    assert 5 not in out.images.image_ids.tolist() and len(out.images.image_ids) == 7
    # the good cameras are untouched, and the changed images' depth is gone
    keep = [i for i in range(8) if i not in (2, 5)]
    for i in keep:
        k = int(np.flatnonzero(out.images.image_ids == i)[0])
        np.testing.assert_array_equal(out.images.cam_from_world[k], cams[i])
    assert np.all(out.z[(graph.image == 2) | on5] == 0) and np.all(out.z[graph.image == 0] > 0)
    assert not out.excluded[graph.image == 2].any()  # exact pixels: every one an inlier


def test_recheck_leaves_cameras_alone_when_off_or_without_evidence() -> None:
    cams, X = orbit()
    graph, xy, z, conf = observations(cams, X)
    images = images_of(cams)
    images.cam_from_world[2] = rotated_about_origin(cams[2], 40.0)
    off = recheck_aligned(graph, xy, z, conf, images, LocaliseOptions(recheck=False))
    assert off.rows == {} and off.checked == 0 and off.images is images
    # without depth no track is located by another image: nothing is judged
    none = recheck_aligned(graph, xy, np.zeros_like(z), conf, images, LocaliseOptions())
    assert none.rows == {} and none.checked == 0
    # a small disagreement under the re-check ratio is left as it is
    images.cam_from_world[2] = rotated_about_origin(cams[2], 0.05)
    assert recheck_aligned(graph, xy, z, conf, images, LocaliseOptions()).rows == {}


@pytest.fixture(scope="module")
def misplaced(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A room orbit whose subsets seat about one view in five at a random pose (the simulated
    backend's ``outlier_rate``), among them views that only that subset holds."""
    root = tmp_path_factory.mktemp("recheck")
    data = root / "data"
    small_room(data, frames=30, seed=5)
    w = root / "w"
    w.mkdir()
    (w / "merg3r.yaml").write_text(json.dumps({
        "infer-subset": {"backend": "simulated",
                         "backend_options": {"outlier_rate": 0.2, "seed": 2}},
        "embed": {"features": "sift"}, "export": {"dense": False},
        "partition": {"subset_size": 16},
    }))  # fmt: skip
    assert cli("run", data / "images", "-w", w) == 0
    return data, w


def _outlier_ids(w: Path) -> set[int]:
    """The images whose aligned camera came from a subset that seated them at a random pose."""
    import pyarrow.parquet as pq

    from merg3r_flow.artifacts import unit_dirs
    from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
    from merg3r_flow.store import open_zarr

    wrong: set[tuple[int, int]] = set()
    for unit in unit_dirs(w / "infer-subset", "infer-subset"):
        _group, attrs = open_zarr(unit / "prediction.zarr", SubsetPredictionGroup)
        wrong |= {(attrs.subset_id, i) for i in json.loads(attrs.info["outlier_image_ids"])}
    rows = pq.read_table(w / "align" / "cameras.parquet").to_pylist()
    return {r["image_id"] for r in rows if (r["primary_subset"], r["image_id"]) in wrong}


def test_track_relocalises_the_cameras_their_subsets_misplaced(
    misplaced: tuple[Path, Path], tmp_path: Path
) -> None:
    import pyarrow.parquet as pq

    data, w = misplaced
    outliers = _outlier_ids(w)
    assert len(outliers) >= 2, outliers
    rows = pq.read_table(w / "track" / "cameras.parquet").to_pylist()
    # rows of aligned cameras: the re-checked ones (agreed counted) and those only moved with
    # their camera group (on this render subset 0's ten cameras, which align had placed about
    # 30 degrees off through misplaced shared frames: 114 of 3,587 correspondences agreed
    # before the move, 3,495 after)
    checked = {r["image_id"]: r for r in rows if r["aligned"] and r["agreed"] is not None}
    assert set(checked) == outliers
    moved = [r for r in rows if r["aligned"] and r["agreed"] is None]
    assert all(r["corrected_group"] is not None and r["registered"] for r in moved)
    assert not outliers & {r["image_id"] for r in moved}
    for r in checked.values():
        assert r["registered"] and r["reason"] is None and r["round"] is None
        n = r["correspondences"]
        assert r["agreed"] < 0.5 * n and r["inliers"] > 0.6 * n  # at least 120 of 165 here
    summary = json.loads((w / "track" / "manifest.json").read_text())["summary"]
    assert summary["relocalised_images"] == len(outliers) and summary["dropped_images"] == 0
    # their matches reached the tracks through the fundamental-matrix fallback of match
    pairs = pq.read_table(w / "match" / "pairs.parquet").to_pylist()
    assert all(
        any(p["fundamental"] > 0 for p in pairs if i in (p["image_a"], p["image_b"]))
        for i in outliers
    )
    fates = {r["image_id"]: r for r in pq.read_table(w / "export" / "images.parquet").to_pylist()}
    assert all(fates[i]["registered"] for i in outliers)
    auc = auc30(w, data)
    assert auc > 99.0, auc

    # without the re-check the misplaced cameras stay where their subsets put them
    off = rerun_track_with(w, tmp_path / "w", {"localise": {"recheck": False}})
    assert not any(r["agreed"] is not None for r in pq.read_table(off / "track" /
                   "cameras.parquet").to_pylist())  # fmt: skip
    assert auc30(off, data) < auc - 5.0


def test_leave_one_out_median_leaves_the_observation_out() -> None:
    from merg3r_flow.tracks.recheck import leave_one_out_median

    # track 0: points 1, 2, 3, 100 (x); track 1: one point and one observation without
    track = np.array([0, 0, 0, 0, 1, 1])
    X = np.zeros((6, 3))
    X[:, 0] = [1.0, 2.0, 3.0, 100.0, 7.0, 0.0]
    has = np.array([True, True, True, True, True, False])
    med, support = leave_one_out_median(track, 2, X, has)
    np.testing.assert_array_equal(support, [3, 3, 3, 3, 0, 1])
    np.testing.assert_allclose(med[:4, 0], [3.0, 3.0, 2.0, 2.0])
    assert np.isnan(med[4]).all() and med[5, 0] == 7.0


@pytest.mark.parametrize("floor", [0.3, 0.5])
def test_a_replacing_pose_needs_recheck_min_ratio_not_min_inlier_ratio(floor: float) -> None:
    """Image 2 is misplaced and 60% of its matches are wrong: the pose found from the rest
    (about 40% inliers) replaces the aligned one above ``recheck_min_ratio``, else the camera
    is dropped."""
    cams, X = orbit()
    graph, xy, z, conf = observations(cams, X)
    images = images_of(cams)
    images.cam_from_world[2] = rotated_about_origin(cams[2], 40.0)
    on2 = np.flatnonzero(graph.image == 2)
    rng = np.random.default_rng(4)
    wrong = rng.choice(on2, int(0.6 * len(on2)), replace=False)
    xy[wrong] = rng.uniform([0, 0], [W, H], (len(wrong), 2))
    out = recheck_aligned(graph, xy, z, conf, images, LocaliseOptions(recheck_min_ratio=floor))
    row = out.rows[2]
    if floor == 0.3:
        assert row["registered"] and 0.3 < row["inliers"] / row["correspondences"] < 0.5
        k2 = int(np.flatnonzero(out.images.image_ids == 2)[0])
        np.testing.assert_allclose(out.images.cam_from_world[k2], cams[2], atol=1e-3)
        assert out.excluded[wrong].all()  # the wrong matches leave the tracks
    else:
        assert not row["registered"] and "recheck_min_ratio" in row["reason"]
        assert 2 not in out.images.image_ids.tolist()


def test_a_well_placed_camera_with_many_wrong_matches_is_kept() -> None:
    """Image 3 is where it should be but 55% of its matches are wrong (a symmetric scene):
    its pose agrees with under half of its correspondences, no pose does clearly better, and it
    stays as aligned."""
    cams, X = orbit()
    graph, xy, z, conf = observations(cams, X)
    images = images_of(cams)
    on3 = np.flatnonzero(graph.image == 3)
    rng = np.random.default_rng(7)
    wrong = rng.choice(on3, int(0.55 * len(on3)), replace=False)
    xy[wrong] = rng.uniform([0, 0], [W, H], (len(wrong), 2))
    out = recheck_aligned(graph, xy, z, conf, images, LocaliseOptions())
    assert out.rows == {} and out.checked == 8
    np.testing.assert_array_equal(out.images.cam_from_world, cams)
