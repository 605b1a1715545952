"""load_reference on every accepted layout, and its errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.io.colmap import write_colmap_model
from merg3r_flow.io.ply import write_ply
from merg3r_flow.io.reference import load_reference
from merg3r_flow.io.transforms_json import write_transforms_json


def cams(names: list[str]) -> CameraSet:
    n = len(names)
    R = Rotation.random(n, random_state=3).as_matrix()
    t = np.random.default_rng(4).normal(size=(n, 3))
    return CameraSet(
        names,
        np.concatenate([R, t[:, :, None]], 2),
        np.tile(np.eye(3), (n, 1, 1)),
        [4] * n,
        [4] * n,
    )


def test_synthetic_dataset_layout(tmp_path: Path) -> None:
    scene = ["f2.png", "f0.png", "f1.png"]
    write_colmap_model(tmp_path / "gt", cams(scene))
    pts = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    nrm = np.tile(np.float32([0, 0, 1]), (10, 1))
    write_ply(tmp_path / "gt" / "points.ply", pts, normals=nrm, rgb=np.zeros((10, 3)))
    frames = [
        {"name": "f2.png", "video_index": 2, "role": "scene"},
        {"name": "f0.png", "video_index": 0, "role": "scene"},
        {"name": "d0.png", "video_index": None, "role": "distractor"},
        {"name": "f1.png", "video_index": 1, "role": "scene"},
    ]
    (tmp_path / "gt" / "scene.json").write_text(json.dumps({"frames": frames, "options": {}}))
    ref = load_reference(tmp_path)
    assert ref.source == "synth"
    assert ref.cameras.names == tuple(scene)
    assert ref.distractors == ("d0.png",)
    assert ref.video_order == ("f0.png", "f1.png", "f2.png")
    np.testing.assert_allclose(ref.points, pts)
    np.testing.assert_allclose(ref.normals, nrm)


def test_synthetic_dataset_bad_role(tmp_path: Path) -> None:
    write_colmap_model(tmp_path / "gt", cams(["a.png"]))
    frames = [{"name": "a.png", "video_index": 0, "role": "hero"}]
    (tmp_path / "gt" / "scene.json").write_text(json.dumps({"frames": frames}))
    with pytest.raises(InputError, match="roles"):
        load_reference(tmp_path)


def test_dataset_colmap_and_transforms_layouts(tmp_path: Path) -> None:
    c = cams(["a.png", "b.png", "c.png"])
    write_colmap_model(tmp_path / "ds" / "gt", c)
    write_colmap_model(tmp_path / "rec" / "sparse" / "0", c, binary=True, points=np.ones((2, 3)))
    write_transforms_json(tmp_path / "nerf" / "transforms.json", c)
    a = load_reference(tmp_path / "ds")
    b = load_reference(tmp_path / "rec")
    d = load_reference(tmp_path / "nerf")
    e = load_reference(tmp_path / "nerf" / "transforms.json")
    assert (a.source, b.source, d.source, e.source) == (
        "dataset",
        "colmap",
        "transforms_json",
        "transforms_json",
    )
    assert a.points is None and b.points.shape == (2, 3)
    for ref in (a, b, d, e):
        np.testing.assert_allclose(ref.cameras.cam_from_world, c.cam_from_world, atol=1e-12)


def test_nothing_readable(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        load_reference(tmp_path / "missing")
    with pytest.raises(InputError, match="no reference found"):
        load_reference(tmp_path)
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(InputError, match="unsupported reference file"):
        load_reference(tmp_path / "x.txt")
