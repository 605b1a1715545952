"""The exported COLMAP model, reloaded with pycolmap and compared with the BA tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.export.colmap_model import build_model, colmap_intrinsics, write_model
from merg3r_flow.export.inputs import (
    BundleAdjusted,
    check_sizes,
    image_names,
    read_bundle,
    read_catalogue,
)
from merg3r_flow.schemas.bundle import BAObservationRow
from merg3r_flow.store import write_table
from tests.export.scene import FakeBAParams, check_model_against_bundle, fabricate

DROPPED = 3  # an image the fake BA leaves unregistered


def _bundle(w: Path, tmp: Path, **kw: object) -> tuple[BundleAdjusted, Path]:
    ba = tmp / "bundle-adjust"
    fabricate(w / "align", w / "track", ba, FakeBAParams(drop_image=DROPPED, **kw))
    return read_bundle(ba), ba


def _export(w: Path, tmp: Path, bundle: BundleAdjusted, binary: bool = True, **kw: object):
    import pycolmap

    rec, counts = build_model(bundle, image_names(w / "embed"), **kw)
    model = write_model(rec, tmp / "sparse", binary=binary)
    return pycolmap.Reconstruction(str(model)), counts, model


@pytest.mark.parametrize(("binary", "shared"), [(True, False), (False, True)])
def test_model_reloads_with_cameras_points_tracks_and_errors(
    export_scene: tuple[Path, Path], tmp_path: Path, binary: bool, shared: bool
) -> None:
    _, w = export_scene
    bundle, _ = _bundle(w, tmp_path, shared=shared)
    rec, counts, model = _export(w, tmp_path, bundle, binary=binary)
    ext = ".bin" if binary else ".txt"
    assert sorted(p.name for p in model.iterdir()) == sorted(
        f"{s}{ext}" for s in ("cameras", "images", "points3D", "rigs", "frames")
    )
    assert model == tmp_path / "sparse" / "0"
    assert counts.cameras == rec.num_cameras() == (1 if shared else len(bundle.cameras))
    assert counts.points == len(bundle.points) > 100 and counts.points_without_observations == 0
    assert counts.observations == len(bundle.observations) < bundle.observations.total
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    check_model_against_bundle(rec, bundle, image_names(w / "embed"), absent=DROPPED)
    # observed keypoints only: every 2D point is linked
    assert all(im.num_points2D() == im.num_points3D for im in rec.images.values())


def test_simple_radial_camera_reprojects_like_the_ba(
    export_scene: tuple[Path, Path], tmp_path: Path
) -> None:
    _, w = export_scene
    bundle, _ = _bundle(w, tmp_path, shared=True, k1=0.04)
    rec, counts, _ = _export(w, tmp_path, bundle)
    assert counts.cameras == 1
    assert {c.model.name for c in rec.cameras.values()} == {"SIMPLE_RADIAL"}
    check_model_against_bundle(rec, bundle, image_names(w / "embed"), absent=DROPPED)


def test_camera_model_choices(export_scene: tuple[Path, Path], tmp_path: Path) -> None:
    _, w = export_scene
    bundle, _ = _bundle(w, tmp_path, shared=True)
    rec, _, _ = _export(w, tmp_path, bundle, camera_model="SIMPLE_PINHOLE")
    (camera,) = rec.cameras.values()
    K = bundle.cameras.K[0]
    assert camera.model.name == "SIMPLE_PINHOLE"
    np.testing.assert_allclose(camera.params, [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5])
    rec, counts, _ = _export(w, tmp_path, bundle, per_image=True)
    assert counts.cameras == rec.num_cameras() == len(bundle.cameras)
    assert len({tuple(c.params) for c in rec.cameras.values()}) == 1

    K = np.array([[100.0, 0, 40], [0, 104.0, 30], [0, 0, 1]])
    assert colmap_intrinsics(K, 0.0, "PINHOLE", "auto", "x") == ("PINHOLE", (100, 104, 40.5, 30.5))
    with pytest.raises(ConfigError, match="too different for one focal"):
        colmap_intrinsics(K, 0.01, "SIMPLE_RADIAL", "auto", "image 7")  # would need OPENCV
    with pytest.raises(ConfigError, match="too different for one focal"):
        colmap_intrinsics(K, 0.0, "PINHOLE", "SIMPLE_PINHOLE", "image 7")
    with pytest.raises(ConfigError, match=r"k1=0\.01 that it would drop"):
        colmap_intrinsics(K, 0.01, "SIMPLE_RADIAL", "PINHOLE", "image 7")
    K[1, 1] = 100.0
    assert colmap_intrinsics(K, 0.01, "SIMPLE_RADIAL", "auto", "x") == (
        "SIMPLE_RADIAL",
        (100.0, 40.5, 30.5, 0.01),
    )
    assert colmap_intrinsics(K, 0.0, "PINHOLE", "SIMPLE_RADIAL", "x") == (
        "SIMPLE_RADIAL",
        (100.0, 40.5, 30.5, 0.0),
    )
    K[0, 1] = 0.5
    with pytest.raises(InputError, match="skew"):
        colmap_intrinsics(K, 0.0, "PINHOLE", "auto", "x")


def test_all_keypoints_link_the_observed_ones(
    export_scene: tuple[Path, Path], tmp_path: Path
) -> None:
    import pycolmap

    from merg3r_flow.features.store import FeatureStore

    _, w = export_scene
    bundle, _ = _bundle(w, tmp_path)
    store = FeatureStore(w / "embed" / "features.zarr")
    rec, counts, _ = _export(w, tmp_path, bundle, keypoints="all", keypoints_of=store.keypoints)
    obs = bundle.observations
    total = 0
    for image_id in bundle.cameras.image_ids.tolist():
        image = rec.images[image_id + 1]
        kps = store.keypoints(image_id)
        total += len(kps)
        assert image.num_points2D() == len(kps)
        np.testing.assert_allclose(np.array([p.xy for p in image.points2D]) - 0.5, kps, atol=1e-5)
        sel = obs.image_id == image_id
        ids = np.array([p.point3D_id for p in image.points2D], np.uint64)
        np.testing.assert_array_equal(ids[obs.keypoint_id[sel]], obs.track_id[sel] + 1)
        others = np.setdiff1d(np.arange(len(kps)), obs.keypoint_id[sel])
        assert np.all(ids[others] == pycolmap.INVALID_POINT3D_ID)
    assert counts.points2d == total > counts.observations

    with pytest.raises(InputError, match="differ from the BA observations"):
        build_model(bundle, image_names(w / "embed"), keypoints="all",
                    keypoints_of=lambda i: store.keypoints(i) + 0.25)  # fmt: skip


def test_bad_bundle_tables_are_input_errors(
    export_scene: tuple[Path, Path], tmp_path: Path
) -> None:
    _, w = export_scene
    _, ba = _bundle(w, tmp_path)
    table = pq.read_table(ba / "observations.parquet")
    cols = {k: table.column(k).to_numpy(zero_copy_only=False) for k in table.column_names}

    def rewrite(**changes: np.ndarray) -> None:
        write_table(ba / "observations.parquet", BAObservationRow, {**cols, **changes})

    image = cols["image_id"].copy()
    image[0] = DROPPED
    kept = cols["kept"].copy()
    kept[0] = True
    rewrite(image_id=image, kept=kept)
    with pytest.raises(InputError, match=f"kept observation of unregistered image {DROPPED}"):
        read_bundle(ba)
    # two kept observations of one keypoint (in different tracks)
    first = np.flatnonzero(cols["kept"])[:2]
    image, keypoint = cols["image_id"].copy(), cols["keypoint_id"].copy()
    image[first[1]], keypoint[first[1]] = image[first[0]], keypoint[first[0]]
    rewrite(image_id=image, keypoint_id=keypoint)
    with pytest.raises(InputError, match="kept in two tracks"):
        read_bundle(ba)
    rewrite()
    bundle = read_bundle(ba)
    # cameras must be at the images' original size
    catalogue = read_catalogue(w / "embed")
    check_sizes(bundle.cameras, catalogue)
    first_image = int(bundle.cameras.image_ids[0])
    name, width, height = catalogue[first_image]
    catalogue[first_image] = (name, 2 * width, 2 * height)
    with pytest.raises(InputError, match="cameras must be at the original resolution"):
        check_sizes(bundle.cameras, catalogue)
    (ba / "points.parquet").unlink()
    with pytest.raises(InputError, match=r"points.parquet: bundle-adjust output is missing"):
        read_bundle(ba)


def test_model_write_is_atomic_and_replaces_the_other_format(
    export_scene: tuple[Path, Path], tmp_path: Path
) -> None:
    _, w = export_scene
    bundle, _ = _bundle(w, tmp_path)
    rec, _, model = _export(w, tmp_path, bundle, binary=True)
    write_model(rec, tmp_path / "sparse", binary=False)
    assert {p.suffix for p in model.iterdir()} == {".txt"}

    class Broken:
        def write_binary(self, path: str) -> None:
            (Path(path) / "cameras.bin").write_bytes(b"half")
            raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_model(Broken(), tmp_path / "sparse", binary=True)  # type: ignore[arg-type]
    assert {p.suffix for p in model.iterdir()} == {".txt"}  # the previous model is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle-adjust", "sparse"]


def test_text_format_refuses_names_with_spaces() -> None:
    from merg3r_flow.errors import InputError
    from merg3r_flow.export.colmap_model import check_text_names

    check_text_names(["a.png", "dir/b.jpg"])
    with pytest.raises(InputError, match=r"'room 01.png' and 1 more.*--model-format binary"):
        check_text_names(["ok.png", "room 01.png", "tab\there.png"])
