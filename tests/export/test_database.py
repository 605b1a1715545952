"""``merg3r export --database``: a COLMAP database of our features and verified matches that
pycolmap's own mappers reconstruct from (:mod:`merg3r_flow.export.database`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.export.database import pair_blocks, relative_geometry
from merg3r_flow.geometry.rotations import so3_exp


def _cli(*argv: object) -> int:
    from merg3r_flow.cli.app import build_app, run_cli
    from merg3r_flow.pipeline import Pipeline
    from merg3r_flow.stages import STAGES

    return run_cli(build_app(lambda: Pipeline(STAGES)), [str(a) for a in argv])


def test_relative_geometry_satisfies_the_epipolar_constraint() -> None:
    rng = np.random.default_rng(0)
    K1 = np.array([[400.0, 0, 160.5], [0, 410.0, 120.5], [0, 0, 1]])
    K2 = np.array([[380.0, 0, 150.5], [0, 380.0, 125.5], [0, 0, 1]])
    T1 = np.concatenate([so3_exp(np.array([0.1, -0.2, 0.05])), [[0.1], [0.0], [4.0]]], 1)
    T2 = np.concatenate([so3_exp(np.array([-0.1, 0.3, 0.0])), [[-0.5], [0.2], [4.2]]], 1)
    X = rng.uniform(-1, 1, (20, 3))
    pose, E, F = relative_geometry(T1, K1, T2, K2)
    x1 = X @ T1[:, :3].T + T1[:, 3]
    x2 = X @ T2[:, :3].T + T2[:, 3]
    np.testing.assert_allclose(x1 @ pose[:, :3].T + pose[:, 3], x2, atol=1e-12)
    u1 = x1 @ K1.T
    u2 = x2 @ K2.T
    u1, u2 = u1 / u1[:, 2:], u2 / u2[:, 2:]
    residual = np.einsum("ni,ij,nj->n", u2, F, u1) / np.linalg.norm(F)
    np.testing.assert_allclose(residual, 0.0, atol=1e-9)
    n1, n2 = x1 / x1[:, 2:], x2 / x2[:, 2:]
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", n2, E, n1), 0.0, atol=1e-12)


def test_pair_blocks_group_the_rows_of_each_pair() -> None:
    a = np.array([3, 1, 3, 1, 2])
    b = np.array([4, 2, 4, 5, 4])
    blocks = pair_blocks(a, b)
    assert [(x, y) for x, y, _ in blocks] == [(1, 2), (1, 5), (2, 4), (3, 4)]
    assert [r.tolist() for _, _, r in blocks] == [[1], [3], [4], [0, 2]]
    assert pair_blocks(np.zeros(0, np.int64), np.zeros(0, np.int64)) == []


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A finished run on a small room orbit (simulated backend, SIFT, two subsets), exported
    with ``--database``."""
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("database")
    data = root / "data"
    generate(
        SynthOptions(scene="room", num_frames=24, width=160, height=120, texture_size=128, seed=2),
        data,
    )
    w = root / "w"
    w.mkdir()
    (w / "merg3r.yaml").write_text(json.dumps({
        "infer-subset": {"backend": "simulated"}, "embed": {"features": "sift"},
        "export": {"dense": False, "database": True}, "partition": {"subset_size": 14},
    }))  # fmt: skip
    assert _cli("run", data / "images", "-w", w) == 0
    return data, w


def test_the_database_holds_our_images_keypoints_and_matches(exported: tuple[Path, Path]) -> None:
    import pyarrow.parquet as pq
    import pycolmap

    from merg3r_flow.features.store import FeatureStore, features_path

    _data, w = exported
    path = w / "export" / "database.db"
    assert path.is_file()
    catalog = {r["image_id"]: r["relpath"] for r in pq.read_table(w / "embed" / "catalog.parquet")
               .to_pylist()}  # fmt: skip
    feats = FeatureStore(features_path(w / "embed"))
    matches = pq.read_table(w / "match" / "matches.parquet").to_pydict()
    rec = pycolmap.Reconstruction(w / "export" / "sparse" / "0")
    db = pycolmap.Database.open(str(path))
    try:
        images = {im.name: im for im in db.read_all_images()}
        assert set(images) == {catalog[int(i)] for i in feats.image_ids}
        for image_id in feats.image_ids.tolist()[:5]:
            kp = db.read_keypoints(images[catalog[image_id]].image_id)
            np.testing.assert_allclose(kp[:, :2], feats.keypoints(image_id) + 0.5, atol=1e-4)
        assert db.num_inlier_matches() == len(matches["image_a"])
        # a registered image's camera is the exported one, marked as a focal-length prior
        model = {im.name: im for im in rec.images.values()}
        name = next(iter(model))
        camera = db.read_camera(images[name].camera_id)
        np.testing.assert_allclose(camera.params, rec.cameras[model[name].camera_id].params)
        assert camera.has_prior_focal_length
        pair_ids, geometries = db.read_two_view_geometries()
        assert len(pair_ids) == len(set(zip(matches["image_a"], matches["image_b"], strict=True)))
        calibrated = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        assert all(g.config == calibrated for g in geometries)  # every image is registered
    finally:
        db.close()
    summary = json.loads((w / "export" / "manifest.json").read_text())["summary"]
    assert summary["database_images"] == len(images)
    assert summary["database_matches"] == len(matches["image_a"])


@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_pycolmap_maps_our_database_like_our_model(
    exported: tuple[Path, Path], tmp_path: Path, mapper: str
) -> None:
    """pycolmap's incremental mapper, and its global one (GLOMAP, merged into COLMAP 4), on
    the database alone (no extraction, no matching) register every image, with the relative
    rotations of our model."""
    import pycolmap

    from merg3r_flow.geometry.rotations import relative_rotation_angle

    data, w = exported
    database = tmp_path / "database.db"
    shutil.copy(w / "export" / "database.db", database)
    out = tmp_path / "sparse"
    out.mkdir()
    run = pycolmap.incremental_mapping if mapper == "incremental" else pycolmap.global_mapping
    maps = run(database, data / "images", out)
    assert maps, "no model"
    theirs = max(maps.values(), key=lambda r: r.num_reg_images())
    ours = pycolmap.Reconstruction(w / "export" / "sparse" / "0")
    assert theirs.num_reg_images() == ours.num_reg_images()

    def rotations(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
        return {im.name: im.cam_from_world().rotation.matrix() for im in rec.images.values()
                if im.has_pose}  # fmt: skip

    R_ours, R_theirs = rotations(ours), rotations(theirs)
    names = sorted(R_ours)
    errors = [
        np.degrees(relative_rotation_angle(R_ours[a] @ R_ours[b].T, R_theirs[a] @ R_theirs[b].T))
        for a in names for b in names if a < b
    ]  # fmt: skip
    assert np.median(errors) < 1.0 and np.max(errors) < 5.0, (np.median(errors), np.max(errors))


def test_no_database_unless_asked(exported: tuple[Path, Path], tmp_path: Path) -> None:
    _data, w0 = exported
    w = tmp_path / "w"
    shutil.copytree(w0, w)
    assert _cli("export", w, "--no-database") == 0
    assert not (w / "export" / "database.db").exists()
