"""``merg3r report``: one self-contained HTML file, rendered in headless Chromium."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from merg3r_flow.pipeline import default_pipeline

from .conftest import FRAMES, Browser, cli

EXTERNAL = re.compile(r"""(src|href)\s*=\s*["']?(https?:|//)|url\(\s*["']?(https?:|//)""", re.I)


@pytest.fixture(scope="module")
def report(workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report") / "index.html"
    assert cli("report", workspace, "--out", out) == 0
    return out


def test_report_is_self_contained_with_a_section_per_stage(report: Path) -> None:
    text = report.read_text(encoding="utf-8")
    assert not EXTERNAL.search(text), EXTERNAL.search(text)
    for name in default_pipeline().names:
        assert f'<section id="{name}">' in text, name
    assert '<section id="eval">' in text
    srcs = re.findall(r'<img[^>]+src="([^"]+)"', text)
    assert srcs and all(
        s.startswith(("data:image/png;base64,", "data:image/jpeg;base64,")) for s in srcs
    )
    thumbs = [s for s in srcs if s.startswith("data:image/jpeg")]
    assert len(thumbs) == FRAMES  # every image of a small scene, outliers included
    assert text.count('class="tile outlier"') >= 1  # this scene has an ordering outlier
    for title in ("Similarity matrix", "Subset membership", "Match graph", "Track statistics",
                  "loss curve", "Top-down", "Alignment residuals"):  # fmt: skip
        assert title in text, title


def test_report_of_a_partial_workspace(workspace_copy: Path) -> None:
    """Stages that have not run are listed as missing, not errors; the default path is used."""
    import shutil

    names = default_pipeline().names
    for name in names[names.index("infer-subset") :]:
        shutil.rmtree(workspace_copy / name)
    shutil.rmtree(workspace_copy / "eval")
    assert cli("report", workspace_copy) == 0
    text = (workspace_copy / "report" / "index.html").read_text(encoding="utf-8")
    for name in ("embed", "order", "partition"):
        assert f'<section id="{name}">' in text
    assert '<section id="infer-subset">' not in text and '<section id="eval">' not in text
    assert text.count("<td class='missing'>missing</td>") == len(names) - 3


def test_report_renders_in_chromium(report: Path, browser: Browser, tmp_path: Path) -> None:
    dom = browser.dump_dom(report)
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))
    images = int(attrs["images"])
    assert images == len(re.findall(r"<img\b", report.read_text(encoding="utf-8")))
    assert images > FRAMES
    assert int(attrs["images-loaded"]) == images, attrs

    png = browser.screenshot(report, tmp_path / "report.png", 1200, 3000)
    pixels = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    assert pixels.shape[:2] == (3000, 1200)
    colours = np.unique(pixels.reshape(-1, 3)[::7], axis=0)
    assert len(colours) > 200, "screenshot looks blank"
    assert np.mean(np.any(pixels < 200, axis=2)) > 0.02  # text and figures, not white only
