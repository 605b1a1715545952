"""PLY writer/reader round trips and malformed files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.errors import InputError
from merg3r_flow.io.ply import read_ply, write_ply


def test_round_trip_float32_with_normals_rgb_extra(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(100, 3)).astype(np.float32)
    normals = rng.normal(size=(100, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(100, 3))
    conf = rng.uniform(size=100)
    track = rng.integers(0, 1000, size=100).astype(np.int32)
    path = tmp_path / "sub" / "cloud.ply"
    write_ply(path, xyz, normals=normals, rgb=rgb, extra={"confidence": conf, "track": track})
    assert [p.name for p in path.parent.iterdir()] == ["cloud.ply"]  # no temporary left
    header = path.read_bytes()[:400].split(b"end_header")[0].decode()
    assert "binary_little_endian" in header and "property float x" in header
    back = read_ply(path)
    assert back["xyz"].dtype == np.float32
    np.testing.assert_array_equal(back["xyz"], xyz)
    np.testing.assert_array_equal(back["normals"], normals)
    np.testing.assert_array_equal(back["rgb"], rgb.astype(np.uint8))
    np.testing.assert_array_equal(back["confidence"], conf)
    np.testing.assert_array_equal(back["track"], track)


def test_float64_is_kept_exactly(tmp_path: Path) -> None:
    xyz = np.random.default_rng(1).normal(size=(5, 3))
    write_ply(tmp_path / "a.ply", xyz)
    back = read_ply(tmp_path / "a.ply")
    assert back["xyz"].dtype == np.float64
    np.testing.assert_array_equal(back["xyz"], xyz)
    assert set(back) == {"xyz"}


def test_empty_cloud(tmp_path: Path) -> None:
    write_ply(tmp_path / "e.ply", np.zeros((0, 3), np.float32))
    assert read_ply(tmp_path / "e.ply")["xyz"].shape == (0, 3)


def test_reads_ascii_with_faces(tmp_path: Path) -> None:
    text = (
        "ply\nformat ascii 1.0\ncomment test\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
        "property uchar blue\nproperty float alpha\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0 255 0 0 0.5\n1 0 0 0 255 0 1\n0 1 0 0 0 255 1\n3 0 1 2\n"
    )
    (tmp_path / "a.ply").write_text(text)
    back = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(back["xyz"], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(back["rgb"], [[255, 0, 0], [0, 255, 0], [0, 0, 255]])
    np.testing.assert_allclose(back["alpha"], [0.5, 1, 1])


def test_reads_big_endian_after_a_list_element(tmp_path: Path) -> None:
    header = (
        b"ply\nformat binary_big_endian 1.0\nelement face 2\nproperty list uchar int idx\n"
        b"element vertex 2\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
    )
    faces = (
        bytes([2]) + np.array([0, 1], ">i4").tobytes() + bytes([1]) + np.array([1], ">i4").tobytes()
    )
    verts = np.array([[1.5, 2.5, 3.5], [-1, -2, -3]], ">f8").tobytes()
    (tmp_path / "b.ply").write_bytes(header + faces + verts)
    np.testing.assert_array_equal(
        read_ply(tmp_path / "b.ply")["xyz"], [[1.5, 2.5, 3.5], [-1, -2, -3]]
    )


def test_malformed_files_raise_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_ply(tmp_path / "missing.ply")
    (tmp_path / "x.ply").write_text("hello\n")
    with pytest.raises(InputError, match="not a PLY"):
        read_ply(tmp_path / "x.ply")
    write_ply(tmp_path / "t.ply", np.ones((10, 3), np.float32))
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-7])
    with pytest.raises(InputError, match="truncated"):
        read_ply(tmp_path / "t.ply")


def test_writer_rejects_bad_shapes(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        write_ply(tmp_path / "a.ply", np.zeros((4, 2)))
    with pytest.raises(ValueError):
        write_ply(tmp_path / "a.ply", np.zeros((4, 3)), rgb=np.zeros((3, 3)))
    with pytest.raises(ValueError):
        write_ply(tmp_path / "a.ply", np.zeros((4, 3)), extra={"x": np.zeros(4)})
