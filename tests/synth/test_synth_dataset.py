"""The dataset writer: layout, ground-truth conventions, determinism, atomicity, validation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from merg3r_flow.errors import ConfigError, UserError
from merg3r_flow.io.colmap import read_colmap_model
from merg3r_flow.io.ply import read_ply
from merg3r_flow.synth import SynthOptions, generate, make_options
from merg3r_flow.synth import dataset as dataset_mod

TINY = {"width": 40, "height": 30, "texture_size": 32, "cloud_points": 4000}


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_layout_gt_conventions_and_distractors(tmp_path: Path) -> None:
    opts = SynthOptions(scene="room", num_frames=12, distractors=4, seed=1, **TINY)
    out = tmp_path / "ds"
    summary = generate(opts, out)
    assert summary.num_frames == 12 and summary.num_distractors == 4 and summary.cloud_points > 0
    meta = json.loads((out / "gt" / "scene.json").read_text())
    assert meta["generator"] == "merg3r-flow synth" and meta["options"]["seed"] == 1
    frames = meta["frames"]
    assert len(frames) == 16
    assert [f["video_index"] for f in frames] == list(range(16))
    roles = [f["role"] for f in frames]
    assert roles.count("distractor") == 4 and roles.count("scene") == 12
    names = [f["name"] for f in frames]
    assert sorted(names) == sorted(p.name for p in (out / "images").iterdir())
    numbers = [int(n[4:9]) for n in names]
    assert sorted(numbers) == list(range(16)) and numbers != list(range(16))  # shuffled
    scene_names = [f["name"] for f in frames if f["role"] == "scene"]

    cameras, points = read_colmap_model(out / "gt")
    assert set(cameras.names) == set(scene_names)
    assert points is not None and len(points) > 0
    group = zarr.open_group(str(out / "gt" / "depth.zarr"), mode="r")
    assert list(group.attrs["image_names"]) == scene_names
    depth = group["depth"]
    assert depth.shape == (12, 30, 40) and depth.chunks == (1, 30, 40)
    assert depth.dtype == np.float32

    # reference points project where the depth maps say they are
    cloud = read_ply(out / "gt" / "points.ply")
    xyz = np.asarray(cloud["xyz"], np.float64)
    np.testing.assert_allclose(np.linalg.norm(cloud["normals"], axis=1), 1.0, atol=1e-5)
    cams = cameras.select(scene_names)
    np.testing.assert_allclose(cams.K[0], opts.intrinsics(), atol=1e-9)
    depths = depth[:]
    matched = np.zeros(len(xyz), bool)
    beyond = total = 0
    for i in range(len(cams)):
        pc = xyz @ cams.R[i].T + cams.t[i]
        z = pc[:, 2]
        uv = pc @ cams.K[i].T
        u, v = np.rint(uv[:, 0] / z).astype(int), np.rint(uv[:, 1] / z).astype(int)
        inside = (z > 0) & (u >= 0) & (u < 40) & (v >= 0) & (v < 30)
        d = depths[i, v[inside], u[inside]]
        close = np.abs(d - z[inside]) < 0.03 * z[inside]
        matched[np.nonzero(inside)[0][close]] = True
        beyond += int((d > z[inside] * 1.03).sum())  # seen through a surface point: wrong
        total += int(inside.sum())
    assert matched.mean() > 0.9
    assert beyond / total < 0.05


def test_unshuffled_names_follow_video_order(tmp_path: Path) -> None:
    opts = SynthOptions(scene="turntable", num_frames=10, shuffle=False, image_format="jpg", **TINY)
    generate(opts, tmp_path / "ds")
    frames = json.loads((tmp_path / "ds" / "gt" / "scene.json").read_text())["frames"]
    assert [f["name"] for f in frames] == [f"img_{i:05d}.jpg" for i in range(10)]
    import cv2

    img = cv2.imread(str(tmp_path / "ds" / "images" / "img_00000.jpg"))
    assert img.shape == (30, 40, 3)


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path) -> None:
    opts = SynthOptions(scene="turntable", num_frames=10, distractors=2, **TINY)
    generate(opts, tmp_path / "a")
    generate(opts, tmp_path / "b")
    generate(opts.model_copy(update={"seed": 5}), tmp_path / "c")
    a, b, c = _files(tmp_path / "a"), _files(tmp_path / "b"), _files(tmp_path / "c")
    assert a == b
    imgs_a = [v for k, v in sorted(a.items()) if k.startswith("images/")]
    imgs_c = [v for k, v in sorted(c.items()) if k.startswith("images/")]
    assert imgs_a != imgs_c


def test_crash_leaves_no_dataset_and_overwrite_rules(tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "ds"
    calls = {"n": 0}
    real = dataset_mod._write_image

    def failing(path: Path, rgb: np.ndarray, fmt: str, exif: bytes | None = None) -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("injected failure")
        real(path, rgb, fmt, exif)

    monkeypatch.setattr(dataset_mod, "_write_image", failing)
    opts = SynthOptions(scene="room", num_frames=10, **TINY)
    with pytest.raises(RuntimeError, match="injected"):
        generate(opts, out)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary folder left behind
    monkeypatch.setattr(dataset_mod, "_write_image", real)

    out.mkdir()
    (out / "old.txt").write_text("x")
    with pytest.raises(UserError, match="--overwrite"):
        generate(opts, out)
    generate(opts, out, overwrite=True)
    assert not (out / "old.txt").exists() and (out / "gt" / "scene.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


@pytest.mark.parametrize(
    ("values", "culprit"),
    [
        ({"num_frames": 5}, "num_frames"),
        ({"num_frames": 20000}, "num_frames"),
        ({"width": 0}, "width"),
        ({"scene": "castle"}, "scene"),
        ({"texture_size": 100}, "texture_size"),
        ({"distractors": -1}, "distractors"),
        ({"colour": True}, "colour"),
    ],
)
def test_option_validation_errors_name_the_parameter(values: dict, culprit: str) -> None:
    with pytest.raises(ConfigError, match=culprit):
        make_options(**values)


def test_cli_command_writes_dataset_and_rejects_bad_input(tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from merg3r_flow.cli.synth import synth_command

    app = typer.Typer()
    app.command()(synth_command)
    out = tmp_path / "cli"
    args = [str(out), "--scene", "turntable", "--frames", "10", "--width", "24", "--height", "18"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "10 frames" in result.output and (out / "gt" / "points.ply").is_file()
    bad = CliRunner().invoke(app, [str(tmp_path / "x"), "--frames", "3"])
    assert isinstance(bad.exception, ConfigError) and "num_frames" in str(bad.exception)
    again = CliRunner().invoke(app, args)
    assert isinstance(again.exception, UserError) and "--overwrite" in str(again.exception)
    # the texture and reference-cloud options reach the render (recorded in scene.json)
    tex = tmp_path / "tex"
    extra = ["--texture-size", "64", "--texture-tiling", "mirrored", "--cloud-points", "3000"]
    result = CliRunner().invoke(app, [str(tex), *args[1:], *extra])
    assert result.exit_code == 0, result.output
    recorded = json.loads((tex / "gt" / "scene.json").read_text())["options"]
    assert (recorded["texture_size"], recorded["texture_tiling"]) == (64, "mirrored")
    assert recorded["cloud_points"] == 3000
    bad = CliRunner().invoke(app, [str(tmp_path / "y"), *args[1:], "--texture-size", "100"])
    assert isinstance(bad.exception, ConfigError) and "texture_size" in str(bad.exception)


def test_internet_collection_varies_cameras_and_keeps_exact_ground_truth(tmp_path: Path) -> None:
    """Per-photo sizes, aspect ratios and focal lengths, EXIF on the cameras that write it, and
    ground truth (cameras, padded depth) that matches each photo."""
    import zarr

    from merg3r_flow.imageio import exif_camera
    from merg3r_flow.io.reference import load_reference
    from merg3r_flow.synth.collection import CAMERAS

    out = tmp_path / "internet"
    opts = SynthOptions(
        scene="turntable", num_frames=16, width=160, height=120, texture_size=64,
        cloud_points=2000, collection="internet", image_format="jpg", distractors=2,
    )  # fmt: skip
    assert opts.resolved_trajectory() == "random"
    generate(opts, out)
    ref = load_reference(out).cameras
    sizes = {(int(w), int(h)) for w, h in zip(ref.width, ref.height, strict=True)}
    assert len(sizes) >= 4 and max(max(s) for s in sizes) <= 160
    assert any(w < h for w, h in sizes)  # portrait photos too
    focal = ref.K[:, 0, 0] / np.maximum(ref.width, ref.height)
    assert focal.max() / focal.min() > 1.2
    group = zarr.open_group(str(out / "gt" / "depth.zarr"), mode="r")
    names = list(group.attrs["image_names"])
    depth = np.asarray(group["depth"][:])
    for i, name in enumerate(ref.names):
        w, h = int(ref.width[i]), int(ref.height[i])
        from PIL import Image

        with Image.open(out / "images" / name) as im:
            assert im.size == (w, h)
        d = depth[names.index(name)]
        assert group.attrs["image_sizes"][names.index(name)] == [w, h]
        assert not d[h:].any() and not d[:, w:].any()  # padding beyond the photo
        cam = exif_camera(out / "images" / name)
        assert cam.make_model in {f"{a} {b}" for a, b, _ in CAMERAS}
        if cam.focal_35mm is not None:  # the EXIF focal length is the truth, to the mm
            f = cam.focal_px(w, h)
            assert abs(f - ref.K[i, 0, 0]) <= 0.04 * ref.K[i, 0, 0]
    again = tmp_path / "again"
    generate(opts, again)
    for p in (out / "images").iterdir():
        assert (again / "images" / p.name).read_bytes() == p.read_bytes()
