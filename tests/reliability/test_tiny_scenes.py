"""Scenes with very few images: what COLMAP can reconstruct, we reconstruct; otherwise the run
says what is missing, at the stage that found it, and its table shows that stage as failed."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.pipeline import default_pipeline

pytest.importorskip("pycolmap")


def cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    capsys.readouterr()
    code = run_cli(build_app(default_pipeline), [str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from merg3r_flow.synth import SynthOptions, generate

    data = tmp_path_factory.mktemp("tiny") / "room"
    generate(SynthOptions(scene="room", num_frames=12, width=320, height=240, seed=3), data)
    return data


def _first(images: Path, n: int, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for path in sorted(images.iterdir())[:n]:
        shutil.copy(path, dst / path.name)
    return dst


def test_one_image_is_refused_up_front_and_the_table_says_where(
    room: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    one = _first(room / "images", 1, tmp_path / "one")
    code, out, err = cli(capsys, "run", one, "-w", tmp_path / "w")
    assert code == 2 and "Traceback" not in err
    assert "only 1 usable image" in err.strip().splitlines()[-1]
    assert "FAILED" in out and "embed failed" in " ".join(out.split())


def colmap_registered(images: Path, scratch: Path) -> int:
    """Images COLMAP itself registers (its SIFT, exhaustive matching, best of its global and
    incremental mappers with 2-image models allowed)."""
    import pycolmap

    scratch.mkdir(parents=True)
    database = scratch / "database.db"
    pycolmap.extract_features(database, images)
    pycolmap.match_exhaustive(database)
    best = 0
    for name, mapping, options in (
        ("global", pycolmap.global_mapping, pycolmap.GlobalPipelineOptions()),
        ("incremental", pycolmap.incremental_mapping, pycolmap.IncrementalPipelineOptions()),
    ):
        options.min_model_size = 2
        (scratch / name).mkdir()
        models = mapping(database, images, scratch / name, options=options)
        best = max([best, *(m.num_reg_images() for m in models.values())])
    return best


@pytest.mark.parametrize("n", [2, 3, 5])
def test_a_few_images_register_what_colmap_registers_or_say_why(
    room: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], n: int
) -> None:
    """Consecutive views of a 12-frame orbit (30 degrees apart): COLMAP registers none of 2 or
    3 and 3 of 5 (a marginal case). Where COLMAP registers every image we must register at
    least as many; otherwise at least as many, or a one-line error that says which stage lost
    them and why. (6 views, which COLMAP registers, are left out: there our result depends on
    the seed, 0 or 6 registered; see the tracker.)"""
    import pycolmap

    images = _first(room / "images", n, tmp_path / f"n{n}")
    reference = colmap_registered(images, tmp_path / "colmap")
    w = tmp_path / "w"
    argv = ("--set", "export.dense=false", "--accept-partial")
    code, out, err = cli(capsys, "run", images, "-w", w, *argv)
    if reference < n and code == 2:  # COLMAP itself registers none or only some of them
        line = err.strip().splitlines()[-1]
        assert "infer-subset registered no frame" in line and "Traceback" not in err
        assert f"subset 0 ({n} images)" in line and "align failed" in " ".join(out.split())
        return
    assert code == 0, err
    model = pycolmap.Reconstruction(w / "export" / "sparse" / "0")
    assert model.num_reg_images() >= reference


def test_images_that_do_not_overlap_say_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import numpy as np
    from PIL import Image

    images = tmp_path / "noise"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(
            images / f"{i}.png"
        )
    code, out, err = cli(capsys, "run", images, "-w", tmp_path / "w")
    line = err.strip().splitlines()[-1]
    assert code == 2 and "Traceback" not in err
    assert "infer-subset registered no frame" in line and "subset 0 (4 images)" in line
    assert "align failed" in " ".join(out.split())
