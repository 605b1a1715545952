"""``merg3r export`` end to end on a tiny synthetic room (simulated backend, SIFT tracks).

The bundle adjustment is the test stand-in of :mod:`tests.export.scene` (align's cameras and
the track points) unless the real stage is registered, for the test that says so.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.eval.pointcloud_metrics import pointcloud_metrics
from merg3r_flow.geometry.sim3 import apply_sim3, umeyama
from merg3r_flow.io.ply import read_ply
from merg3r_flow.io.reference import load_reference
from merg3r_flow.results import workspace_cameras
from merg3r_flow.schemas.bundle import ExportStats
from merg3r_flow.store import read_json
from tests.export.scene import (
    check_model_against_bundle,
    cli,
    pipeline,
    real_bundle_adjust_registered,
)

PIPE = pipeline()
DROPPED = 3


def _summary(w: Path, stage: str) -> dict:
    return json.loads((w / stage / "manifest.json").read_text())["summary"]


def _centres(pose: np.ndarray) -> np.ndarray:
    return -np.einsum("nji,nj->ni", pose[:, :, :3], pose[:, :, 3])


def _dense_against_truth(data: Path, w: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances of the dense points (moved into the GT frame by the camera-centre Sim(3)) to
    the GT cloud, their colours and the colours of their nearest GT points."""
    from scipy.spatial import cKDTree

    cams, _ = workspace_cameras(w)
    ref = load_reference(data)
    index = ref.cameras.index()
    gt_pose = ref.cameras.cam_from_world[[index[n] for n in cams.names]]
    sim = umeyama(_centres(cams.cam_from_world), _centres(gt_pose))
    cloud = read_ply(w / "export" / "dense.ply")
    xyz = apply_sim3(sim, cloud["xyz"].astype(np.float64))
    dist, nearest = cKDTree(ref.points).query(xyz)
    gt_rgb = read_ply(data / "gt" / "points.ply")["rgb"]
    metrics = pointcloud_metrics(xyz, ref.points)
    assert metrics.completion_median < 0.1, metrics  # the walls are covered
    return dist, cloud["rgb"], gt_rgb[nearest]


def test_export_writes_model_clouds_and_stats(workspace: tuple[Path, Path]) -> None:
    data, w = workspace
    assert cli(PIPE, "bundle-adjust", w, "--drop-image", DROPPED) == 0
    assert cli(PIPE, "export", w) == 0
    out = w / "export"
    stats = read_json(out / "stats.json", ExportStats)
    summary = _summary(w, "export")
    registered = _summary(w, "bundle-adjust")["images"]
    assert stats.model_dir == "sparse/0" and stats.model_format == "binary"
    assert stats.images == registered == summary["images"] and summary["unregistered"] == 1
    assert stats.points == summary["points"] > 100 and stats.observations > stats.points
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["outputs"]) == {
        "sparse", "images.parquet", "sparse.ply", "dense.ply", "stats.json", "images",
        "transforms.json",
    }  # fmt: skip

    # the model is what the rest of the project finds as the workspace's cameras
    cams, where = workspace_cameras(w)
    assert Path(where) == out / "sparse" / "0" and len(cams.names) == registered
    assert all(n.endswith(".png") for n in cams.names)

    sparse = read_ply(out / "sparse.ply")
    assert len(sparse["xyz"]) == stats.points and set(sparse) >= {"rgb", "confidence", "error"}
    dense = read_ply(out / "dense.ply")
    assert dense["xyz"].dtype == np.float32 and dense["rgb"].dtype == np.uint8
    assert dense["confidence"].dtype == np.float32 and np.all(dense["confidence"] > 0)
    assert len(dense["xyz"]) == stats.dense_points == summary["dense_points"] > 5000
    assert stats.dense_frames == registered and stats.dense_ply == "dense.ply"
    assert stats.voxel_size is not None and stats.voxel_size > 0
    # de-duplication merged overlapping views: fewer points than lifted pixels
    assert stats.dense_points < 0.9 * summary["dense_points_lifted"]

    dist, rgb, gt_rgb = _dense_against_truth(data, w)
    print("dense accuracy (m): median", np.median(dist), "p90", np.quantile(dist, 0.9))
    assert np.median(dist) < 0.05 and np.quantile(dist, 0.9) < 0.15
    near = dist < 0.05
    corr = [np.corrcoef(rgb[near, c], gt_rgb[near, c])[0, 1] for c in range(3)]
    assert min(corr) > 0.4, corr  # colours come from the right pixels


def test_budget_formats_and_options(workspace: tuple[Path, Path]) -> None:
    _, w = workspace
    assert cli(PIPE, "bundle-adjust", w, "--shared") == 0
    assert cli(PIPE, "export", w, "--dense-max-points", "1500") == 0
    stats = read_json(w / "export" / "stats.json", ExportStats)
    summary = _summary(w, "export")
    assert 0 < stats.dense_points <= 1500 and summary["dense_coarsenings"] > 0
    assert stats.voxel_size == pytest.approx(
        summary["dense_start_voxel"] * 2 ** summary["dense_coarsenings"], rel=1e-6
    )
    assert stats.cameras == 1  # the BA shared its intrinsics
    assert len(read_ply(w / "export" / "dense.ply")["xyz"]) == stats.dense_points

    argv = ("--model-format", "text", "--no-dense", "--no-sparse-ply", "--voxel-size", "0.1",
            "--image-files", "none", "--no-transforms-json")  # fmt: skip
    assert cli(PIPE, "export", w, *argv) == 0
    stats = read_json(w / "export" / "stats.json", ExportStats)
    assert stats.dense_ply is None and stats.dense_points == 0 and stats.voxel_size is None
    assert not (w / "export" / "dense.ply").exists()
    assert not (w / "export" / "sparse.ply").exists()
    assert {p.suffix for p in (w / "export" / "sparse" / "0").iterdir()} == {".txt"}
    assert sorted(json.loads((w / "export" / "manifest.json").read_text())["outputs"]) == [
        "images.parquet",
        "sparse",
        "stats.json",
    ]
    assert len(workspace_cameras(w)[0].names) == stats.images

    # a given voxel edge is used as is (no coarsening within the default budget)
    assert cli(PIPE, "export", w, "--voxel-size", "0.05", "--dense-stride", "2") == 0
    stats = read_json(w / "export" / "stats.json", ExportStats)
    assert stats.voxel_size == 0.05 and _summary(w, "export")["dense_coarsenings"] == 0


def test_missing_inputs_are_clear_errors(
    workspace: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    _, w = workspace
    assert cli(PIPE, "export", w) == 2
    assert "run `merg3r bundle-adjust" in capsys.readouterr().err
    assert cli(PIPE, "bundle-adjust", w) == 0
    from merg3r_flow.catalog import image_paths

    moved = next(iter(image_paths(w / "embed").values()))  # the session scene's image
    backup = moved.with_suffix(".bak")
    moved.rename(backup)
    try:
        assert cli(PIPE, "export", w) == 2
        err = capsys.readouterr().err
        assert f"{moved}: image file is gone" in err and "--no-dense-colours" in err
        assert not (w / "export" / "manifest.json").exists()
        assert cli(PIPE, "export", w, "--no-dense-colours", "--image-files", "none") == 0
        grey = read_ply(w / "export" / "dense.ply")["rgb"]
        assert np.all(grey == 128)
    finally:
        backup.rename(moved)


@pytest.mark.skipif(
    not real_bundle_adjust_registered(), reason="the bundle-adjust stage is not registered yet"
)
def test_export_after_the_real_bundle_adjustment(workspace: tuple[Path, Path]) -> None:
    import pycolmap

    from merg3r_flow.export.inputs import image_names, read_bundle

    data, w = workspace
    pipe = pipeline(real_bundle_adjust=True)
    assert cli(pipe, "bundle-adjust", w, "--iterations", "100") == 0
    assert cli(pipe, "export", w) == 0
    bundle = read_bundle(w / "bundle-adjust")
    rec = pycolmap.Reconstruction(str(w / "export" / "sparse" / "0"))
    observed = np.isin(bundle.points.track_id, bundle.observations.track_id)
    assert rec.num_points3D() == int(observed.sum()) > 100
    check_model_against_bundle(rec, bundle, image_names(w / "embed"))
    dist, _, _ = _dense_against_truth(data, w)
    assert np.median(dist) < 0.05
