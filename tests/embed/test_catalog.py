"""Catalogue scan: formats, sorting, bad files, duplicates, symlinks, unicode, video."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from merg3r_flow.catalog import (
    CatalogOptions,
    catalog_input,
    check_relpath,
    extract_video_frames,
    records_to_table,
    scan_folder,
    table_to_records,
)
from merg3r_flow.errors import InputError


def _img(h: int = 24, w: int = 32, seed: int = 0) -> Image.Image:
    rng = np.random.default_rng(seed)
    return Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


def test_formats_sorted_ids_and_facts(tmp_path: Path) -> None:
    _img(seed=1).save(tmp_path / "b.png")
    _img(seed=2).save(tmp_path / "a.JPG", quality=90)
    _img(seed=3).save(tmp_path / "c.TIFF")
    _img(seed=4).save(tmp_path / "d.webp")
    _img(40, 20, seed=5).save(tmp_path / "e.bmp")
    Image.fromarray(np.zeros((20, 30), np.uint8)).save(tmp_path / "f_gray.png")
    (tmp_path / "sub").mkdir()
    Image.fromarray(np.zeros((30, 30, 4), np.uint8), "RGBA").save(tmp_path / "sub" / "g.png")
    (tmp_path / "notes.txt").write_text("not an image")
    res = scan_folder(tmp_path)
    rel = [r.relpath for r in res.records]
    assert rel == ["a.JPG", "b.png", "c.TIFF", "d.webp", "e.bmp", "f_gray.png", "sub/g.png"]
    assert [r.image_id for r in res.records] == list(range(7))
    assert all(r.status == "ok" for r in res.records)
    e = res.records[4]
    assert (e.width, e.height, e.channels, e.bit_depth) == (20, 40, 3, 8)
    assert res.records[5].channels == 1 and res.records[6].channels == 4
    assert res.ignored == ["notes.txt"]
    assert len(res.records[0].sha256) == 64
    assert table_to_records(records_to_table(res.records)) == res.records


def test_bad_files_aggregated_and_skip_bad(tmp_path: Path) -> None:
    _img().save(tmp_path / "good.png")
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "text.png").write_text("hello")
    _ok, buf = cv2.imencode(".jpg", np.full((64, 64, 3), 128, np.uint8))
    (tmp_path / "trunc.jpg").write_bytes(buf.tobytes()[: len(buf) // 3])
    _img(4, 4).save(tmp_path / "tiny.png")
    with pytest.raises(InputError) as info:
        scan_folder(tmp_path)
    msg = str(info.value)
    assert msg.startswith("4 bad image file(s)")
    for name in ("empty.jpg (zero-byte file)", "text.png", "trunc.jpg", "tiny.png (too small"):
        assert name in msg
    assert "--skip-bad" in msg and "\n" not in msg
    res = scan_folder(tmp_path, CatalogOptions(skip_bad=True))
    by = {r.relpath: r for r in res.records}
    assert by["good.png"].status == "ok"
    assert {k for k, r in by.items() if r.status == "bad"} == {
        "empty.jpg",
        "text.png",
        "trunc.jpg",
        "tiny.png",
    }
    assert [r.relpath for r in res.usable()] == ["good.png"]


def test_error_lists_first_few_and_count(tmp_path: Path) -> None:
    _img().save(tmp_path / "ok.png")
    for i in range(8):
        (tmp_path / f"bad{i}.png").write_bytes(b"")
    with pytest.raises(InputError, match=r"8 bad image file\(s\).*and 3 more"):
        scan_folder(tmp_path)


def test_duplicates_flagged(tmp_path: Path) -> None:
    _img(seed=1).save(tmp_path / "a.png")
    (tmp_path / "b.png").write_bytes((tmp_path / "a.png").read_bytes())
    _img(seed=2).save(tmp_path / "c.png")
    res = scan_folder(tmp_path)
    assert [r.duplicate_of for r in res.records] == [None, 0, None]
    assert [r.relpath for r in res.usable()] == ["a.png", "c.png"]


def test_symlinks(tmp_path: Path) -> None:
    inside = tmp_path / "in"
    outside = tmp_path / "out"
    inside.mkdir()
    outside.mkdir()
    _img(seed=1).save(inside / "a.png")
    _img(seed=2).save(outside / "secret.png")
    os.symlink(outside / "secret.png", inside / "escape.png")
    os.symlink(inside / "a.png", inside / "alias.png")
    os.symlink(outside, inside / "linkdir")
    with pytest.raises(InputError, match=r"escape\.png \(symlink points outside"):
        scan_folder(inside)
    res = scan_folder(inside, CatalogOptions(skip_bad=True))
    by = {r.relpath: r for r in res.records}
    assert set(by) == {"a.png", "alias.png", "escape.png"}  # linkdir not followed
    assert by["escape.png"].status == "bad" and by["escape.png"].sha256 == ""
    assert by["alias.png"].duplicate_of == by["a.png"].image_id


def test_unicode_and_spaces(tmp_path: Path) -> None:
    folder = tmp_path / "my photos ✓"
    folder.mkdir()
    _img().save(folder / "café au lait 1.jpg")
    _img(seed=9).save(folder / "東京.PNG")
    res = scan_folder(folder)
    assert [r.relpath for r in res.records] == ["café au lait 1.jpg", "東京.PNG"]
    assert all(r.status == "ok" for r in res.records)


def test_empty_and_missing(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no image files"):
        scan_folder(tmp_path)
    with pytest.raises(InputError, match="does not exist"):
        scan_folder(tmp_path / "nope")


@pytest.mark.parametrize(
    "bad", ["../x.png", "/etc/x.png", "a/../../x.png", "a\\b.png", "a//b.png", "", "C:x.png"]
)
def test_check_relpath_rejects(bad: str) -> None:
    with pytest.raises(InputError, match="unsafe image path"):
        check_relpath(bad)


def test_check_relpath_accepts() -> None:
    assert check_relpath("sub dir/été.png") == "sub dir/été.png"


def _write_video(path: Path, n: int, fps: float) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    assert w.isOpened()
    for i in range(n):
        frame = np.full((48, 64, 3), (i * 10) % 256, np.uint8)
        w.write(frame)
    w.release()


def test_video_extraction(tmp_path: Path) -> None:
    video = tmp_path / "clip.avi"
    _write_video(video, 20, 10.0)
    frames = extract_video_frames(video, tmp_path / "frames", fps=2.0)
    assert [f.frame_index for f in frames] == [0, 5, 10, 15]
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == [f.relpath for f in frames]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temp folder gone
    with pytest.raises(InputError, match="already exists"):
        extract_video_frames(video, tmp_path / "frames", fps=2.0)
    res = catalog_input(video, frames_dir=tmp_path / "ws" / "frames", every_n=4)
    assert [r.relpath for r in res.records] == [f"frame_{i:06d}.png" for i in range(5)]
    assert (res.records[0].width, res.records[0].height) == (64, 48)
    gray = np.asarray(Image.open(tmp_path / "ws" / "frames" / "frame_000001.png"))
    assert abs(int(gray.mean()) - 40) <= 3  # frame 4 had value 40


def test_video_errors(tmp_path: Path) -> None:
    (tmp_path / "bad.mp4").write_bytes(b"not a video")
    with pytest.raises(InputError):
        extract_video_frames(tmp_path / "bad.mp4", tmp_path / "f")
    assert not (tmp_path / "f").exists()
    with pytest.raises(InputError, match="frames folder"):
        catalog_input(tmp_path / "bad.mp4")
