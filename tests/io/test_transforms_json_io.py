"""transforms.json (NeRF synthetic / instant-ngp) conversion to cam_from_world OpenCV."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.io.transforms_json import read_transforms_json, write_transforms_json


def test_instant_ngp_round_trip(tmp_path: Path) -> None:
    n = 3
    R = Rotation.random(n, random_state=0).as_matrix()
    t = np.random.default_rng(1).normal(size=(n, 3))
    cams = CameraSet(
        names=[f"{i}.jpg" for i in range(n)],
        cam_from_world=np.concatenate([R, t[:, :, None]], axis=2),
        K=np.tile([[800.0, 0, 479.5], [0, 790.0, 269.5], [0, 0, 1]], (n, 1, 1)),
        width=[960] * n,
        height=[540] * n,
        distortion=np.tile([0.01, -0.02, 0.001, 0.0005], (n, 1)),
    )
    write_transforms_json(tmp_path / "transforms.json", cams)
    meta = json.loads((tmp_path / "transforms.json").read_text())
    assert meta["cx"] == pytest.approx(480.0)  # COLMAP-style centre, shared: top level
    assert "cx" not in meta["frames"][0] and meta["frames"][0]["file_path"] == "images/0.jpg"
    back = read_transforms_json(tmp_path)
    assert back.names == cams.names
    np.testing.assert_allclose(back.cam_from_world, cams.cam_from_world, atol=1e-12)
    np.testing.assert_allclose(back.K, cams.K, atol=1e-12)
    np.testing.assert_allclose(back.distortion, cams.distortion)


def test_opengl_axes_are_converted(tmp_path: Path) -> None:
    # An OpenGL camera at (0, 0, 5) with identity rotation looks down world -z, y up.
    # The world point (0, 1, 0) is in front and above centre: OpenCV y must be negative.
    c2w = np.eye(4)
    c2w[2, 3] = 5.0
    meta = {
        "camera_angle_x": 2 * math.atan(0.5),
        "frames": [{"file_path": "./r_0", "transform_matrix": c2w.tolist()}],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    from PIL import Image

    Image.new("RGBA", (40, 30)).save(tmp_path / "r_0.png")
    cams = read_transforms_json(tmp_path / "transforms.json")
    assert cams.names == ("r_0.png",)
    assert (cams.width[0], cams.height[0]) == (40, 30)
    assert cams.K[0, 0, 0] == pytest.approx(40.0)  # fx = w / (2 tan(fov/2)) = 40 / 1
    assert cams.K[0, 0, 2] == pytest.approx(19.5)
    x_cam = cams.R[0] @ np.array([0.0, 1.0, 0.0]) + cams.t[0]
    np.testing.assert_allclose(x_cam, [0.0, -1.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(cams.centers()[0], [0, 0, 5], atol=1e-12)


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"no transforms\.json"):
        read_transforms_json(tmp_path)
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(InputError, match="cannot parse"):
        read_transforms_json(tmp_path / "transforms.json")
    frame = {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": [frame]}))
    with pytest.raises(InputError, match="w/h"):
        read_transforms_json(tmp_path / "transforms.json")
    meta = {"w": 10, "h": 10, "fl_x": 5, "k3": 0.1, "frames": [frame]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="k3"):
        read_transforms_json(tmp_path / "transforms.json")
