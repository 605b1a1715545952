"""Known intrinsics from COLMAP models, cameras files and EXIF, and the errors they raise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.bundle import intrinsics_from_colmap, intrinsics_from_exif
from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.io.colmap import write_colmap_model

W, H = np.array([640, 640]), np.array([480, 480])
NAMES = ["seq/a.png", "seq/b.png"]


def _cameras(names: list[str], dist: np.ndarray | None = None) -> CameraSet:
    K = np.array([[[500.0, 0, 319.5], [0, 502.0, 239.5], [0, 0, 1]],
                  [[610.0, 0, 321.0], [0, 610.0, 240.0], [0, 0, 1]]])  # fmt: skip
    pose = np.repeat(np.eye(3, 4)[None], 2, axis=0)
    return CameraSet(names, pose, K, W, H, dist)


@pytest.mark.parametrize("binary", [False, True])
def test_model_folder_by_name_and_basename(tmp_path: Path, binary: bool) -> None:
    write_colmap_model(tmp_path, _cameras(["a.png", "seq/b.png"]), binary=binary)
    known = intrinsics_from_colmap(tmp_path, NAMES, W, H, "PINHOLE")
    np.testing.assert_allclose(known.K, _cameras(NAMES).K)  # +0.5 written, -0.5 read back
    assert np.all(known.k1 == 0) and known.source == str(tmp_path)
    with pytest.raises(InputError, match="1 of the 3 images"):
        intrinsics_from_colmap(tmp_path, [*NAMES, "c.png"], np.append(W, 640),
                               np.append(H, 480), "PINHOLE")  # fmt: skip


def test_cameras_file_single_camera_rescaled(tmp_path: Path) -> None:
    f = tmp_path / "cameras.txt"
    f.write_text("# one camera\n1 SIMPLE_RADIAL 320 240 250 160 120 -0.05\n")
    known = intrinsics_from_colmap(f, NAMES, W, H, "SIMPLE_RADIAL")
    K = known.K[0]  # scaled x2; COLMAP centre 160 -> OpenCV 2 * 160 - 0.5
    np.testing.assert_allclose(K, [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    np.testing.assert_allclose(known.K[1], K)
    assert np.all(known.k1 == -0.05)
    # a folder holding only a cameras file is read the same way
    np.testing.assert_allclose(intrinsics_from_colmap(tmp_path, NAMES, W, H,
                                                      "SIMPLE_RADIAL").K, known.K)  # fmt: skip
    with pytest.raises(InputError, match="k1"):
        intrinsics_from_colmap(f, NAMES, W, H, "PINHOLE")
    f.write_text("1 PINHOLE 300 300 250 250 150 150\n")
    with pytest.raises(InputError, match="aspect ratio"):
        intrinsics_from_colmap(f, NAMES, W, H, "PINHOLE")
    f.write_text("1 PINHOLE 640 480 500 500 320 240\n2 PINHOLE 640 480 500 500 320 240\n")
    with pytest.raises(InputError, match="2 cameras and no images"):
        intrinsics_from_colmap(f, NAMES, W, H, "PINHOLE")
    f.write_text("1 OPENCV 640 480 500 500 320 240 0.1 0.02 0 0\n")
    with pytest.raises(InputError, match="beyond k1"):
        intrinsics_from_colmap(f, NAMES, W, H, "SIMPLE_RADIAL")
    f.write_text("1 FULL_OPENCV 640 480 500 500 320 240 0 0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match="FULL_OPENCV"):
        intrinsics_from_colmap(f, NAMES, W, H, "PINHOLE")


def test_bad_paths(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        intrinsics_from_colmap(tmp_path / "nope", NAMES, W, H, "PINHOLE")
    with pytest.raises(InputError, match="no COLMAP"):
        intrinsics_from_colmap(tmp_path, NAMES, W, H, "PINHOLE")
    (tmp_path / "images.txt").write_text("")
    with pytest.raises(InputError, match="not a COLMAP cameras file"):
        intrinsics_from_colmap(tmp_path / "images.txt", NAMES, W, H, "PINHOLE")
    (tmp_path / "cameras.bin").write_bytes(b"\x07")
    with pytest.raises(InputError, match="cannot read"):
        intrinsics_from_colmap(tmp_path / "cameras.bin", NAMES, W, H, "PINHOLE")


def _jpeg(path: Path, size: tuple[int, int], focal35: float | None) -> Path:
    from PIL import Image

    exif = Image.Exif()
    if focal35 is not None:
        exif.get_ifd(0x8769)[0xA405] = focal35
    Image.fromarray(np.zeros((size[1], size[0], 3), np.uint8)).save(path, exif=exif.tobytes())
    return path


def test_exif_35mm_focal(tmp_path: Path) -> None:
    a = _jpeg(tmp_path / "a.jpg", (60, 40), 36)  # 3:2: f = 36 / 36 * 60 px
    b = _jpeg(tmp_path / "b.jpg", (40, 30), 50)  # 4:3: by the diagonal
    known = intrinsics_from_exif([a, b], np.array([60, 40]), np.array([40, 30]))
    np.testing.assert_allclose(known.K[0], [[60, 0, 29.5], [0, 60, 19.5], [0, 0, 1]])
    assert known.K[1, 0, 0] == pytest.approx(50 * 50 / np.hypot(36, 24))
    assert known.source == "exif" and np.all(known.k1 == 0)
    c = _jpeg(tmp_path / "c.jpg", (40, 30), None)
    with pytest.raises(InputError, match="1 of 2 images have no EXIF"):
        intrinsics_from_exif([a, c], np.array([60, 40]), np.array([40, 30]))


def test_exif_identity_tells_zoom_settings_apart(tmp_path: Path) -> None:
    """Two photos of one phone at different 35 mm focal lengths (phones often write only that
    tag) are two cameras; the same setting, or no EXIF at all, is one."""
    from merg3r_flow.imageio import exif_camera

    wide, tele = (_jpeg(tmp_path / f"{n}.jpg", (60, 40), f) for n, f in (("w", 26), ("t", 52)))
    again = _jpeg(tmp_path / "again.jpg", (60, 40), 26)
    bare, bare2 = (_jpeg(tmp_path / f"{n}.jpg", (60, 40), None) for n in ("b", "b2"))
    assert exif_camera(wide).identity != exif_camera(tele).identity
    assert exif_camera(wide).identity == exif_camera(again).identity
    assert exif_camera(bare).identity == exif_camera(bare2).identity
