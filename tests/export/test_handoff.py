"""Issue 22 item 1: ``export`` writes ``images/`` and ``transforms.json`` beside the COLMAP
model, so that nerfstudio and gsplat open ``W/export`` directly.

The convention test projects the scene's points with the transforms.json cameras, converted
back from nerfstudio's convention by this test's own code (not the project's reader), and with
pycolmap's projection of the COLMAP model's cameras: they agree to 1e-6 px, and a missing axis
flip makes them disagree.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from merg3r_flow.export.handoff import link_target, write_images
from tests.export.scene import cli, pipeline

PIPE = pipeline()
DROPPED = 3
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def _files(folder: Path) -> set[str]:
    """Relative paths of the files (and links to files) under ``folder``."""
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if not p.is_dir()}


def _nerfstudio_project(meta: dict, frame: dict, X: np.ndarray) -> np.ndarray:
    """[P, 2] pixels of world points X through one transforms.json frame, read the way
    nerfstudio documents it: camera-to-world with OpenGL camera axes, OPENCV distortion,
    intrinsics from the frame or else the top level, pixel centres at +0.5."""

    def get(key: str) -> float:
        return float(frame[key] if key in frame else meta.get(key, 0.0))

    c2w = np.asarray(frame["transform_matrix"], np.float64)
    world_from_cv = c2w @ OPENGL_FROM_OPENCV  # OpenGL -> OpenCV camera axes
    cam_from_world = np.linalg.inv(world_from_cv)
    cam = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    x, y = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    k1, k2, p1, p2 = (get(k) for k in ("k1", "k2", "p1", "p2"))
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([get("fl_x") * xd + get("cx"), get("fl_y") * yd + get("cy")], axis=1)


def _check_transforms(out: Path, rec, *, wrong_flip_fails: bool = True) -> dict:
    from merg3r_flow.io.colmap import colmap_project

    meta = json.loads((out / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV"
    frames = meta["frames"]
    assert len(frames) == rec.num_images()
    X = np.array([p.xyz for p in rec.points3D.values()])
    assert len(X) > 100
    worst = 0.0
    for frame in frames:
        assert frame["file_path"].startswith("images/")
        name = frame["file_path"][len("images/") :]
        image = rec.find_image_with_name(name)
        assert image is not None, name
        camera = rec.cameras[image.camera_id]
        assert (out / frame["file_path"]).is_file()
        for key, value in (("w", camera.width), ("h", camera.height)):
            assert int(frame.get(key, meta.get(key))) == value
        pose = np.asarray(image.cam_from_world().matrix())
        front = (X @ pose[:, :3].T + pose[:, 3])[:, 2] > 0.1
        ours = _nerfstudio_project(meta, frame, X[front])
        colmap = colmap_project(rec, name, X[front])
        worst = max(worst, float(np.abs(ours - colmap).max()))
        if wrong_flip_fails:  # the same reading without the OpenGL -> OpenCV flip is far off
            flipped = dict(frame, transform_matrix=(
                np.asarray(frame["transform_matrix"]) @ OPENGL_FROM_OPENCV).tolist())  # fmt: skip
            with np.errstate(all="ignore"):
                wrong = _nerfstudio_project(meta, flipped, X[front])
            assert not np.allclose(wrong, colmap, atol=1.0)
    assert worst < 1e-6, worst
    return meta


def test_export_writes_images_and_transforms_json(workspace: tuple[Path, Path]) -> None:
    import pycolmap

    from merg3r_flow.catalog import image_paths
    from merg3r_flow.export.inputs import image_names

    _, w = workspace
    assert cli(PIPE, "bundle-adjust", w, "--drop-image", DROPPED, "--k1", "0.02") == 0
    assert cli(PIPE, "export", w, "--no-dense") == 0
    out = w / "export"
    manifest = json.loads((out / "manifest.json").read_text())
    assert {"images", "transforms.json"} <= set(manifest["outputs"])
    summary = manifest["summary"]

    # pycolmap reads sparse/0 and every image name of the model is under images/
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    model_names = {im.name for im in rec.images.values()}
    names = image_names(w / "embed")
    assert names[DROPPED] not in model_names
    assert _files(out / "images") == model_names  # exactly the registered images
    sources = image_paths(w / "embed")
    by_name = {names[i]: p for i, p in sources.items()}
    for name in model_names:
        link = out / "images" / name
        assert link.is_symlink() and os.path.isabs(os.readlink(link))  # input outside W
        assert link.resolve() == by_name[name].resolve()
        camera = rec.cameras[rec.find_image_with_name(name).camera_id]
        with Image.open(link) as im:
            assert im.size == (camera.width, camera.height)
    assert summary["images_linked"] == len(model_names) and summary["images_copied"] == 0

    meta = _check_transforms(out, rec)
    assert meta["ply_file_path"] == "sparse.ply" and (out / meta["ply_file_path"]).is_file()
    # SIMPLE_RADIAL's k1 is OPENCV's k1, the other coefficients 0; shared by all frames here
    assert {c.model.name for c in rec.cameras.values()} == {"SIMPLE_RADIAL"}
    assert meta["k1"] == pytest.approx(0.02) and meta["k2"] == meta["p1"] == meta["p2"] == 0
    assert all("k1" not in f for f in meta["frames"])
    # per-image cameras: focal lengths differ, so they are written per frame
    assert all("fl_x" in f for f in meta["frames"]) and "fl_x" not in meta

    # copies instead of links; without the sparse PLY no ply_file_path
    assert cli(PIPE, "export", w, "--no-dense", "--image-files", "copy", "--no-sparse-ply") == 0
    assert _files(out / "images") == model_names
    for name in model_names:
        copy = out / "images" / name
        assert not copy.is_symlink() and copy.read_bytes() == by_name[name].read_bytes()
    meta = _check_transforms(out, rec, wrong_flip_fails=False)
    assert "ply_file_path" not in meta

    # neither: no stale folder or json of the earlier run is left, nor recorded
    assert (
        cli(PIPE, "export", w, "--no-dense", "--image-files", "none", "--no-transforms-json") == 0
    )
    assert not (out / "images").exists() and not (out / "transforms.json").exists()
    outputs = json.loads((out / "manifest.json").read_text())["outputs"]
    assert "images" not in outputs and "transforms.json" not in outputs
    assert not list(out.glob(".tmp.*")) and not list(out.glob(".old.*"))


def test_shared_intrinsics_go_to_the_top_level(workspace: tuple[Path, Path]) -> None:
    import pycolmap

    _, w = workspace
    assert cli(PIPE, "bundle-adjust", w, "--shared") == 0
    assert cli(PIPE, "export", w, "--no-dense") == 0
    out = w / "export"
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    meta = _check_transforms(out, rec)
    for key in ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1"):
        assert key in meta and all(key not in f for f in meta["frames"])
    assert meta["k1"] == 0.0


def test_a_removed_source_image_is_a_clear_error(
    workspace: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from merg3r_flow.catalog import image_paths

    _, w = workspace
    assert cli(PIPE, "bundle-adjust", w) == 0
    assert cli(PIPE, "export", w, "--no-dense") == 0
    before = {p: os.readlink(p) for p in (w / "export" / "images").rglob("*") if p.is_symlink()}
    moved = next(iter(image_paths(w / "embed").values()))
    backup = moved.with_suffix(".bak")
    moved.rename(backup)
    try:
        # the workspace's status is still readable with a link whose target is gone
        assert cli(PIPE, "status", w) == 0
        assert cli(PIPE, "export", w, "--no-dense", "--force") == 2
        err = capsys.readouterr().err
        assert f"{moved}: image file is gone" in err and "--image-files none" in err
        # the earlier folder is left as it was, and no temporary is left beside it
        after = {p: os.readlink(p) for p in (w / "export" / "images").rglob("*") if p.is_symlink()}
        assert after == before
        assert not list((w / "export").glob(".tmp.*"))
        assert cli(PIPE, "export", w, "--no-dense", "--image-files", "none", "--force") == 0
    finally:
        backup.rename(moved)


def _rgb(path: Path, size: tuple[int, int]) -> None:
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), np.uint8)).save(path)


def test_links_inside_the_workspace_are_relative(tmp_path: Path) -> None:
    """Video frames extracted by embed live in ``W/embed/``: their links are relative, and
    survive moving the workspace; sub-folders of the names are kept."""
    w = tmp_path / "w"
    frames = w / "embed" / "frames"
    frames.mkdir(parents=True)
    outside = tmp_path / "data" / "sub"
    outside.mkdir(parents=True)
    _rgb(frames / "frame_000000.png", (8, 6))
    _rgb(outside / "a.png", (8, 6))
    sources = {"frame_000000.png": frames / "frame_000000.png", "sub/a.png": outside / "a.png"}
    counts = write_images(w / "export" / "images", sources, "link", w)
    assert (counts.linked, counts.copied) == (2, 0)
    frame = w / "export" / "images" / "frame_000000.png"
    assert os.readlink(frame) == os.path.join("..", "..", "embed", "frames", "frame_000000.png")
    assert os.readlink(w / "export" / "images" / "sub" / "a.png") == str(outside / "a.png")
    moved = tmp_path / "moved"
    w.rename(moved)
    with Image.open(moved / "export" / "images" / "frame_000000.png") as im:
        assert im.size == (8, 6)
    assert link_target(outside / "a.png", moved / "export/images/sub/a.png", moved) == str(
        outside / "a.png"
    )


def test_links_fall_back_to_copies(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _rgb(tmp_path / "a.png", (8, 6))

    def no_links(*_args: object, **_kwargs: object) -> None:
        raise OSError(1, "Operation not permitted")

    monkeypatch.setattr(os, "symlink", no_links)
    counts = write_images(tmp_path / "images", {"a.png": tmp_path / "a.png"}, "link", tmp_path)
    assert (counts.linked, counts.copied, counts.link_fallbacks) == (0, 1, 1)
    assert "copied instead" in counts.notes[0]
    copy = tmp_path / "images" / "a.png"
    assert not copy.is_symlink() and copy.read_bytes() == (tmp_path / "a.png").read_bytes()


def test_exif_oriented_images_are_written_upright(tmp_path: Path) -> None:
    """The cameras are those of the displayed image; COLMAP, nerfstudio and gsplat do not
    apply EXIF orientation, so the image must be stored upright."""
    from merg3r_flow.imageio import load_rgb

    rgb = np.random.default_rng(1).integers(0, 255, (6, 10, 3), np.uint8)
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    Image.fromarray(rgb).save(tmp_path / "r.jpg", exif=exif, quality=100)
    counts = write_images(tmp_path / "images", {"r.jpg": tmp_path / "r.jpg"}, "link", tmp_path)
    assert counts.oriented == 1 and counts.linked == 0
    out = tmp_path / "images" / "r.jpg"
    assert not out.is_symlink()
    with Image.open(out) as im:
        assert im.size == (6, 10) and im.getexif().get(0x0112, 1) == 1
        stored = np.asarray(im.convert("RGB"), np.float64)
    displayed = load_rgb(tmp_path / "r.jpg").astype(np.float64)
    assert stored.shape == displayed.shape and np.abs(stored - displayed).mean() < 8


def test_a_failed_write_leaves_no_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A write that stops half way (here: the third image) publishes nothing; an earlier
    complete folder stays as it was."""
    sources = {}
    for i in range(4):
        _rgb(tmp_path / f"{i}.png", (4, 4))
        sources[f"{i}.png"] = tmp_path / f"{i}.png"
    final = tmp_path / "export" / "images"
    calls = []
    real = os.symlink

    def flaky(src: str, dst: str, *a: object, **k: object) -> None:
        calls.append(dst)
        if len(calls) == 3:
            raise KeyboardInterrupt  # not an OSError: no fall-back, the write stops
        real(src, dst)

    monkeypatch.setattr(os, "symlink", flaky)
    with pytest.raises(KeyboardInterrupt):
        write_images(final, sources, "link", tmp_path)
    assert not final.exists() and list(final.parent.iterdir()) == []
    monkeypatch.setattr(os, "symlink", real)
    write_images(final, dict(list(sources.items())[:2]), "link", tmp_path)
    calls.clear()
    monkeypatch.setattr(os, "symlink", flaky)
    with pytest.raises(KeyboardInterrupt):
        write_images(final, sources, "link", tmp_path)
    assert _files(final) == {"0.png", "1.png"} and len(list(final.parent.iterdir())) == 1


def _rays_hit_the_points(outputs, rec, names: list[str]) -> None:
    """Every parsed camera's rays through the COLMAP projections of the model's points pass
    through those points (after the parser's own world transform and scale)."""
    import torch

    from merg3r_flow.io.colmap import colmap_project

    X = np.array([p.xyz for p in rec.points3D.values()])
    T = np.asarray(outputs.dataparser_transform, np.float64)
    scale = float(outputs.dataparser_scale)
    for i, name in enumerate(names):
        pose = np.asarray(rec.find_image_with_name(name).cam_from_world().matrix())
        sel = X[(X @ pose[:, :3].T + pose[:, 3])[:, 2] > 0.1][:50]
        uv = colmap_project(rec, name, sel)
        coords = torch.tensor(uv[:, ::-1].copy(), dtype=torch.float32)  # nerfstudio: (y, x)
        index = torch.full((len(uv), 1), i, dtype=torch.long)
        rays = outputs.cameras.generate_rays(camera_indices=index, coords=coords)
        o = rays.origins.double().numpy()
        d = rays.directions.double().numpy()
        target = scale * (sel @ T[:3, :3].T + T[:3, 3])
        along = np.sum((target - o) * d, axis=1)
        miss = np.linalg.norm(target - o - along[:, None] * d, axis=1)
        assert np.all(along > 0) and np.all(miss / along < 1e-4), (name, miss.max())


def test_nerfstudio_parsers_read_the_export(workspace: tuple[Path, Path]) -> None:
    """nerfstudio's own dataparsers (nerfstudio-data on transforms.json, colmap on sparse/0
    and images/), when nerfstudio is installed: every registered image found, and its rays
    pass through the model's points."""
    ns = pytest.importorskip("nerfstudio.data.dataparsers.nerfstudio_dataparser")
    colmap_parser = pytest.importorskip("nerfstudio.data.dataparsers.colmap_dataparser")
    import pycolmap

    _, w = workspace
    assert cli(PIPE, "bundle-adjust", w, "--drop-image", DROPPED, "--k1", "0.02") == 0
    assert cli(PIPE, "export", w, "--no-dense") == 0
    out = w / "export"
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    same_world = {"orientation_method": "none", "center_method": "none",
                  "auto_scale_poses": False, "eval_mode": "all"}  # fmt: skip

    parsed = ns.NerfstudioDataParserConfig(data=out, **same_world).setup()
    outputs = parsed.get_dataparser_outputs("train")
    files = [Path(f) for f in outputs.image_filenames]
    names = [f.relative_to(out / "images").as_posix() for f in files]
    assert sorted(names) == sorted(im.name for im in rec.images.values())
    assert all(f.is_file() for f in files)
    _rays_hit_the_points(outputs, rec, names)

    parsed = colmap_parser.ColmapDataParserConfig(
        data=out, colmap_path=Path("sparse/0"), downscale_factor=1,
        assume_colmap_world_coordinate_convention=False, **same_world,
    ).setup()  # fmt: skip
    outputs = parsed.get_dataparser_outputs("train")
    files = [Path(f) for f in outputs.image_filenames]
    names = [f.relative_to(out / "images").as_posix() for f in files]
    assert sorted(names) == sorted(im.name for im in rec.images.values())
    assert all(f.is_file() for f in files)
    assert len(outputs.metadata["points3D_xyz"]) == rec.num_points3D()
    _rays_hit_the_points(outputs, rec, names)


def test_a_folder_of_links_is_recorded_as_links(tmp_path: Path) -> None:
    """The manifest records a link as itself (its target path; hash and size alike), so a
    target that is edited or removed later neither breaks the size check nor counts as a
    modified export output."""
    from merg3r_flow.manifests import hash_outputs
    from merg3r_flow.staleness import output_modified

    _rgb(tmp_path / "a.png", (8, 6))
    write_images(tmp_path / "export" / "images", {"a.png": tmp_path / "a.png"}, "link", tmp_path)
    record = hash_outputs(tmp_path / "export", ["images"], "export")["images"]
    folder = tmp_path / "export" / "images"
    assert record.bytes == (folder / "a.png").lstat().st_size
    (tmp_path / "a.png").write_bytes(b"edited")
    assert not output_modified(folder, record, verify=True)
    (tmp_path / "a.png").unlink()
    assert not output_modified(folder, record, verify=True)
