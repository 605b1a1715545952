"""COLMAP model round trips (text and binary), pixel-centre convention and errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from merg3r_flow.errors import InputError, UserError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.io.colmap import (
    colmap_project,
    load_reconstruction,
    read_colmap_model,
    write_colmap_model,
)


def make_cameras(n: int = 4) -> CameraSet:
    rng = np.random.default_rng(0)
    R = Rotation.random(n, random_state=1).as_matrix()
    t = rng.normal(size=(n, 3))
    K = np.array(
        [[[500.0 + 10 * i, 0, 319.5 - i], [0, 505.0 + i, 239.5 + i], [0, 0, 1]] for i in range(n)]
    )
    dist = np.zeros((n, 4))
    dist[1] = [0.08, -0.03, 0.001, -0.002]
    return CameraSet(
        names=[f"img_{i}.png" for i in range(n)],
        cam_from_world=np.concatenate([R, t[:, :, None]], axis=2),
        K=K,
        width=[640] * n,
        height=[480] * n,
        distortion=dist,
    )


@pytest.mark.parametrize("binary", [False, True])
def test_round_trip_with_points(tmp_path: Path, binary: bool) -> None:
    cams = make_cameras()
    pts = np.random.default_rng(2).normal(size=(7, 3))
    colors = np.random.default_rng(3).integers(0, 256, size=(7, 3))
    write_colmap_model(tmp_path / "m", cams, binary=binary, points=pts, colors=colors)
    ext = ".bin" if binary else ".txt"
    assert (tmp_path / "m" / f"cameras{ext}").is_file()
    back, back_pts = read_colmap_model(tmp_path / "m")
    assert back.names == cams.names
    np.testing.assert_allclose(back.cam_from_world, cams.cam_from_world, atol=1e-12)
    np.testing.assert_allclose(back.K, cams.K, atol=1e-9)
    np.testing.assert_allclose(back.distortion, cams.distortion, atol=1e-12)
    np.testing.assert_array_equal(back.width, cams.width)
    np.testing.assert_allclose(back_pts, pts, atol=1e-12)
    rec = load_reconstruction(tmp_path / "m")
    assert rec.cameras[1].model.name == "PINHOLE"
    assert rec.cameras[2].model.name == "OPENCV"
    # COLMAP stores the principal point in its own pixel centres (+0.5).
    assert rec.cameras[1].principal_point_x == pytest.approx(cams.K[0, 0, 2] + 0.5)


def test_no_points_reads_none_and_files_are_replaced(tmp_path: Path) -> None:
    cams = make_cameras(3)
    (tmp_path / "keep.json").write_text("{}")
    write_colmap_model(tmp_path, cams, binary=True)
    write_colmap_model(tmp_path, cams)  # text replaces the binary model
    assert not (tmp_path / "cameras.bin").exists()
    assert (tmp_path / "keep.json").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".colmap-tmp")]
    _, pts = read_colmap_model(tmp_path)
    assert pts is None


def test_projection_convention_matches_opencv(tmp_path: Path) -> None:
    import cv2

    cams = make_cameras()
    write_colmap_model(tmp_path, cams)
    rec = load_reconstruction(tmp_path)
    rng = np.random.default_rng(4)
    for i in (0, 1):  # pinhole and OPENCV-distorted
        P = cams.cam_from_world[i]
        # Points in front of camera i.
        cam_pts = np.column_stack([rng.uniform(-0.5, 0.5, (20, 2)), rng.uniform(2, 4, 20)])
        world = (cam_pts - P[:, 3]) @ P[:, :3]
        rvec, _ = cv2.Rodrigues(P[:, :3])
        ours, _ = cv2.projectPoints(world, rvec, P[:, 3], cams.K[i], cams.distortion[i])
        theirs = colmap_project(rec, cams.names[i], world)
        np.testing.assert_allclose(ours.reshape(-1, 2), theirs - 0.5, atol=1e-6)


def test_reads_radial_models(tmp_path: Path) -> None:
    (tmp_path / "cameras.txt").write_text(
        "1 SIMPLE_RADIAL 100 80 90 50 40 0.1\n2 RADIAL 100 80 90 50 40 0.1 -0.2\n"
        "3 SIMPLE_PINHOLE 100 80 90 50 40\n"
    )
    (tmp_path / "images.txt").write_text(
        "1 1 0 0 0 0 0 1 1 a.png\n\n2 1 0 0 0 0 0 2 2 b.png\n\n3 1 0 0 0 1 0 0 3 c.png\n\n"
    )
    (tmp_path / "points3D.txt").write_text("")
    cams, pts = read_colmap_model(tmp_path)
    assert pts is None
    np.testing.assert_allclose(cams.distortion, [[0.1, 0, 0, 0], [0.1, -0.2, 0, 0], [0, 0, 0, 0]])
    np.testing.assert_allclose(cams.K[0], [[90, 0, 49.5], [0, 90, 39.5], [0, 0, 1]])
    np.testing.assert_allclose(cams.t[2], [1, 0, 0])


def test_unsupported_model_and_missing_folder(tmp_path: Path) -> None:
    (tmp_path / "cameras.txt").write_text("1 OPENCV_FISHEYE 100 80 90 90 50 40 0.1 0 0 0\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 1 1 a.png\n\n")
    (tmp_path / "points3D.txt").write_text("")
    with pytest.raises(InputError, match="OPENCV_FISHEYE"):
        read_colmap_model(tmp_path)
    with pytest.raises(UserError, match="not found"):
        read_colmap_model(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no COLMAP model"):
        read_colmap_model(tmp_path / "empty")


def test_corrupt_binary_model_is_a_user_error(tmp_path: Path) -> None:
    write_colmap_model(tmp_path, make_cameras(), binary=True)
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cannot read"):
        read_colmap_model(tmp_path)
