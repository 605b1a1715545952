"""Image loading: formats, EXIF orientation, bit depths, alpha, limits."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps

from merg3r_flow.errors import InputError
from merg3r_flow.imageio import (
    apply_orientation,
    load_rgb,
    probe_image,
    resize_max_side,
    resize_min_side,
    verify_decodable,
)


def _rand(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_orientation_matches_pillow(tmp_path: Path, orientation: int) -> None:
    img = Image.fromarray(_rand(4, 7))
    exif = img.getexif()
    exif[0x0112] = orientation
    path = tmp_path / "o.png"
    img.save(path, exif=exif)
    expected = np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("RGB"))
    assert np.array_equal(load_rgb(path), expected)
    info = probe_image(path)
    assert (info.height, info.width) == expected.shape[:2]
    assert info.orientation == orientation


def _png_with_late_exif(path: Path, image: np.ndarray, orientation: int) -> None:
    """A PNG whose eXIf chunk comes after the pixel data (allowed by old writers)."""
    import struct
    import zlib

    Image.fromarray(image).save(path)
    exif = Image.Exif()
    exif[0x0112] = orientation
    payload = exif.tobytes()
    data = path.read_bytes()
    iend = data.rindex(b"IEND") - 4
    chunk = struct.pack(">I", len(payload)) + b"eXIf" + payload
    chunk += struct.pack(">I", zlib.crc32(chunk[4:]) & 0xFFFFFFFF)
    path.write_bytes(data[:iend] + chunk + data[iend:])


def test_png_exif_after_the_pixels_is_read_without_decoding(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from PIL import PngImagePlugin

    from merg3r_flow.imageio import exif_camera

    path = tmp_path / "late.png"
    _png_with_late_exif(path, _rand(4, 7), 6)
    expected = np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("RGB"))
    assert expected.shape[:2] == (7, 4)  # Pillow (decoding) finds the late chunk too
    assert np.array_equal(load_rgb(path), expected)

    def no_decode(self: object) -> None:
        raise AssertionError("probing decoded the pixels")

    monkeypatch.setattr(PngImagePlugin.PngImageFile, "load", no_decode)
    info = probe_image(path)
    assert (info.orientation, info.width, info.height) == (6, 4, 7)
    assert exif_camera(path).make_model is None
    plain = tmp_path / "plain.png"
    Image.fromarray(_rand(4, 7)).save(plain)
    assert probe_image(plain).orientation == 1


def test_jpeg_exif_rotation_size_and_pixels(tmp_path: Path) -> None:
    # Stored 40 wide x 20 high, left half red, right half blue; orientation 6 = rotate 90 CW.
    a = np.zeros((20, 40, 3), np.uint8)
    a[:, :20] = (255, 0, 0)
    a[:, 20:] = (0, 0, 255)
    img = Image.fromarray(a)
    exif = img.getexif()
    exif[0x0112] = 6
    path = tmp_path / "rot.JPG"
    img.save(path, exif=exif, quality=95)
    info = probe_image(path)
    assert (info.width, info.height) == (20, 40)
    out = load_rgb(path)
    assert out.shape == (40, 20, 3)
    # After a clockwise quarter turn the left (red) half is on top.
    assert out[5, 10, 0] > 200 and out[5, 10, 2] < 60
    assert out[35, 10, 2] > 200 and out[35, 10, 0] < 60


def test_gray_rgba_16bit(tmp_path: Path) -> None:
    g = np.arange(30, dtype=np.uint8).reshape(5, 6)
    Image.fromarray(g).save(tmp_path / "g.png")
    out = load_rgb(tmp_path / "g.png")
    assert out.shape == (5, 6, 3) and np.array_equal(out[..., 1], g)

    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 0] = 200
    rgba[:2, :, 3] = 255  # top opaque red, bottom transparent
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    out = load_rgb(tmp_path / "a.png", background=(0, 255, 0))
    assert tuple(out[0, 0]) == (200, 0, 0) and tuple(out[3, 0]) == (0, 255, 0)
    assert probe_image(tmp_path / "a.png").channels == 4

    c16 = np.zeros((3, 5, 3), np.uint16)
    c16[..., 2] = 65535  # BGR order for OpenCV: red channel full
    c16[..., 1] = 257 * 100
    for ext in ("png", "tif"):
        cv2.imwrite(str(tmp_path / f"c16.{ext}"), c16)
        out = load_rgb(tmp_path / f"c16.{ext}")
        assert tuple(out[1, 1]) == (255, 100, 0)
        assert probe_image(tmp_path / f"c16.{ext}").bit_depth == 16
    g16 = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "g16.png"), g16)
    out = load_rgb(tmp_path / "g16.png")
    assert np.array_equal(out[..., 0], np.rint(g16 * 255.0 / 65535).astype(np.uint8))
    assert probe_image(tmp_path / "g16.png").bit_depth == 16


def test_errors_and_limits(tmp_path: Path) -> None:
    (tmp_path / "junk.png").write_bytes(b"this is not an image")
    with pytest.raises(InputError, match=r"junk\.png"):
        load_rgb(tmp_path / "junk.png")
    _ok, buf = cv2.imencode(".jpg", _rand(64, 64))
    (tmp_path / "trunc.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])
    with pytest.raises(InputError, match=r"trunc\.jpg"):
        verify_decodable(tmp_path / "trunc.jpg")
    Image.fromarray(_rand(50, 60)).save(tmp_path / "big.png")
    with pytest.raises(InputError, match="decompression-bomb"):
        load_rgb(tmp_path / "big.png", max_pixels=1000)
    with pytest.raises(InputError, match="not found"):
        load_rgb(tmp_path / "missing.png")


def test_max_side_and_resizes(tmp_path: Path) -> None:
    a = _rand(300, 600)
    Image.fromarray(a).save(tmp_path / "x.jpg", quality=95)
    out = load_rgb(tmp_path / "x.jpg", max_side=100)
    assert out.shape == (50, 100, 3)
    full = load_rgb(tmp_path / "x.jpg")
    assert abs(float(out.mean()) - float(full.mean())) < 3.0
    assert resize_max_side(a, 1000) is a
    assert resize_min_side(a[:10, :20], 40).shape == (40, 80, 3)


def test_apply_orientation_identity() -> None:
    a = _rand(3, 5)
    assert np.array_equal(apply_orientation(a, 1), a)
    assert apply_orientation(a, 6).shape == (5, 3, 3)
