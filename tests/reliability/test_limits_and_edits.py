"""Issue 21, item 7: embed.max_pixels governs above Pillow's own limit, --upto still checks the
later configuration sections, view names a damaged camera table and its fix, and a same-size
edit inside a Zarr chunk makes the stage stale for a plain ``run`` and ``status``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.errors import InputError
from merg3r_flow.imageio import load_rgb, probe_image, verify_decodable
from merg3r_flow.pipeline import default_pipeline


def cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    capsys.readouterr()
    code = run_cli(build_app(default_pipeline), [str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture()
def scene(tmp_path: Path) -> Path:
    from merg3r_flow.synth import SynthOptions, generate

    data = tmp_path / "data"
    generate(SynthOptions(scene="room", num_frames=10, width=96, height=72), data)
    return data


def test_max_pixels_decides_above_pillows_own_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With Pillow's limit below the image (as 179 MP is below embed's default 250 MP), our
    max_pixels alone decides; Pillow's setting is left as it was."""
    path = tmp_path / "big.png"
    Image.fromarray(np.zeros((100, 120, 3), np.uint8)).save(path)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # an error above 2,000 pixels
    assert probe_image(path, max_pixels=20_000).width == 120
    verify_decodable(path, max_pixels=20_000)
    assert load_rgb(path).shape == (100, 120, 3)
    with pytest.raises(InputError, match="exceeds the limit of 5000"):
        probe_image(path, max_pixels=5000)
    assert Image.MAX_IMAGE_PIXELS == 1000


def test_upto_still_checks_the_later_sections(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    code, _out, err = cli(
        capsys, "run", scene / "images", "-w", w, "--upto", "embed",
        "--set", "match.max_pairz=3",
    )  # fmt: skip
    assert code == 2 and "max_pairz" in err and "Traceback" not in err
    assert not (w / "embed" / "manifest.json").exists()  # refused before anything ran


def test_view_names_a_damaged_camera_table_and_its_rerun(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = tmp_path / "w"
    settings = (
        "--set", "embed.features=sift", "--set", "embed.descriptor=histogram",
        "--set", "infer-subset.backend=simulated",
    )  # fmt: skip
    code, _out, _err = cli(capsys, "run", scene / "images", "-w", w, "--upto", "align", *settings)
    assert code == 0
    table = w / "align" / "cameras.parquet"
    table.write_bytes(table.read_bytes()[: len(table.read_bytes()) // 2])
    code, _out, err = cli(capsys, "view", w)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err
    assert "align/cameras.parquet is damaged" in lines[0]
    assert f"merg3r align {w} --force" in lines[0]
    assert "run the pipeline up to align first" not in lines[0]


def test_a_same_size_edit_inside_a_zarr_chunk_makes_the_stage_stale(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The edit keeps every size; the newer modification time makes run and status rehash, so
    embed reruns. A copy that only changes the times (no content change) stays fresh."""
    w = tmp_path / "w"
    settings = ("--set", "embed.features=sift", "--set", "embed.descriptor=histogram")
    assert cli(capsys, "run", scene / "images", "-w", w, "--upto", "embed", *settings)[0] == 0
    first = json.loads((w / "embed" / "manifest.json").read_text())["finished_at"]
    chunk = max(
        (p for p in (w / "embed" / "descriptors.zarr").rglob("*") if p.is_file()),
        key=lambda p: p.stat().st_size,
    )
    data = bytearray(chunk.read_bytes())
    size = chunk.stat().st_size
    # touch only the times first: fresh (rehashed, equal)
    import os

    os.utime(chunk, ns=(chunk.stat().st_atime_ns, chunk.stat().st_mtime_ns + 10**9))
    code, out, _err = cli(capsys, "status", w)
    assert code == 0 and "embed" in out and "fresh" in out and "modified" not in out
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    assert chunk.stat().st_size == size
    code, out, _err = cli(capsys, "status", w)
    embed_row = out[out.index("│ embed") : out.index("│ order")]  # its cells wrap
    assert "stale" in embed_row and "descriptors.zarr" in embed_row and "modified" in embed_row
    assert cli(capsys, "run", scene / "images", "-w", w, "--upto", "embed", *settings)[0] == 0
    again = json.loads((w / "embed" / "manifest.json").read_text())["finished_at"]
    assert again != first
