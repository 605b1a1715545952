"""``merg3r view``: the self-contained WebGL page, loaded in headless Chromium."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from merg3r_flow.inspect.viewer import render_viewer
from merg3r_flow.io.ply import read_ply
from merg3r_flow.workspace import Workspace

from .conftest import Browser, cli

MAX_POINTS = 500
BACKGROUND = np.array([20, 23, 28])  # the canvas clear colour (0.08, 0.09, 0.11)


def _expected(w: Path) -> tuple[int, int]:
    cams = pq.read_table(w / "bundle-adjust" / "cameras.parquet").column("registered")
    clouds = [
        pq.read_table(w / "track" / "tracks.parquet").num_rows,
        pq.read_table(w / "bundle-adjust" / "points.parquet").num_rows,
        len(read_ply(w / "export" / "dense.ply")["xyz"]),
    ]
    return sum(cams.to_pylist()), sum(min(n, MAX_POINTS) for n in clouds)


@pytest.fixture(scope="module")
def page(workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("view") / "view.html"
    assert cli("view", workspace, "--out", out, "--max-points", MAX_POINTS, "--no-open") == 0
    return out


def test_page_is_self_contained_and_embeds_the_cameras(workspace: Path, page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//)""", text)
    assert "<script src" not in text
    data = json.loads(re.search(r"var DATA = (\{.*?\});\n", text).group(1))
    n_cams, n_points = _expected(workspace)
    pose = np.frombuffer(base64.b64decode(data["cameras"]["pose"]), dtype="<f4")
    assert pose.size == 12 * n_cams
    layers = {la["name"]: la for la in data["layers"]}
    assert set(layers) == {"aligned (track points)", "after BA", "dense"}
    sizes = [np.frombuffer(base64.b64decode(la["xyz"]), "<f4").size // 3 for la in data["layers"]]
    assert sum(sizes) == n_points
    assert max(la["total"] for la in data["layers"]) > MAX_POINTS  # the dense cloud was sampled


def test_view_default_path_and_missing_cameras(workspace_copy: Path, tmp_path: Path) -> None:
    assert cli("view", workspace_copy, "--no-open") == 0
    assert (workspace_copy / "report" / "view.html").is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli("view", empty, "--no-open") == 2
    with pytest.raises(Exception, match="no cameras yet"):
        render_viewer(Workspace(empty))


def test_viewer_draws_the_cameras_in_chromium(
    workspace: Path, page: Path, browser: Browser, tmp_path: Path
) -> None:
    dom = browser.dump_dom(page)
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))
    assert "error" not in attrs, attrs
    n_cams, n_points = _expected(workspace)
    assert attrs.get("ready") == "1", attrs
    assert int(attrs["cameras"]) == n_cams
    assert int(attrs["points"]) == n_points
    assert int(attrs["layers"]) == 3

    png = browser.screenshot(page, tmp_path / "view.png", 800, 600)
    pixels = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    scene = pixels[:, 400:]  # right half: the 3D view, away from the layer panel
    drawn = np.any(np.abs(scene - BACKGROUND) > 12, axis=2)
    assert drawn.mean() > 0.002, "nothing was drawn"
    assert drawn.mean() < 0.9, "the canvas was not cleared"
