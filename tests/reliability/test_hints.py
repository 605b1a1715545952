"""Every fix an error message suggests is an option of the command that printed it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.errors import option_hint, set_hint_style
from merg3r_flow.pipeline import default_pipeline
from merg3r_flow.run_pipeline import parse_settings


def command_options(name: str) -> set[str]:
    """Every option spelling (``--skip-bad``, ``--no-dense``, ``--set``) of ``merg3r NAME``."""
    group = typer.main.get_command(build_app(default_pipeline))
    command = group.commands[name]  # type: ignore[attr-defined]
    names: set[str] = set()
    for param in command.params:
        names.update(o for o in [*param.opts, *param.secondary_opts] if o.startswith("--"))
    return names


def check_hints(command: str, message: str) -> int:
    """Assert every ``--option`` in ``message`` is one of ``command``'s, and every ``--set
    STAGE.KEY=VALUE`` a valid setting; returns how many hints were checked."""
    valid = command_options(command)
    checked = 0
    for flag in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", message):
        assert flag in valid, f"`merg3r {command}` has no {flag}: {message}"
        checked += 1
    for item in re.findall(r"--set (\S+=\S+)", message):
        parse_settings([item.rstrip(".,;")], default_pipeline())  # ConfigError if not
    return checked


def cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str]:
    capsys.readouterr()
    code = run_cli(build_app(default_pipeline), [str(a) for a in argv])
    return code, capsys.readouterr().err.strip().splitlines()[-1]


@pytest.fixture()
def bad_folder(tmp_path: Path) -> Path:
    """Two images and a broken symlink."""
    from PIL import Image

    images = tmp_path / "images"
    images.mkdir()
    for i in range(2):
        Image.new("RGB", (64, 48), (40 * i, 90, 30)).save(images / f"{i}.png")
    (images / "broken.png").symlink_to(tmp_path / "nowhere.png")
    return images


def test_bad_file_hints_fit_the_command(
    bad_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, line = cli(capsys, "embed", tmp_path / "a", "--images", bad_folder)
    assert code == 2 and "broken.png" in line and "--skip-bad" in line
    assert check_hints("embed", line) >= 1
    code, line = cli(capsys, "run", bad_folder, "-w", tmp_path / "b")
    assert code == 2 and "broken.png" in line and "--set embed.skip_bad=true" in line
    assert check_hints("run", line) >= 1


def test_missing_images_hint_fits_the_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, line = cli(capsys, "embed", tmp_path / "a")
    assert code == 2 and "--images FOLDER" in line and check_hints("embed", line) >= 1
    code, line = cli(capsys, "run", "-w", tmp_path / "b")
    assert code == 2 and "--set embed.images=FOLDER" in line and check_hints("run", line) >= 1


def test_option_hint_spells_each_kind() -> None:
    try:
        assert option_hint("embed", "skip_bad") == "--skip-bad"
        assert option_hint("export", "dense", False) == "--no-dense"
        assert option_hint("export", "voxel_size", "SIZE") == "--voxel-size SIZE"
        set_hint_style("run")
        assert option_hint("embed", "skip_bad") == "--set embed.skip_bad=true"
        assert option_hint("export", "dense", False) == "--set export.dense=false"
        assert option_hint("bundle-adjust", "lr", 0.0003) == "--set bundle-adjust.lr=0.0003"
    finally:
        set_hint_style("stage")
    for stage, key, value, command in (
        ("export", "dense", False, "export"),
        ("export", "voxel_size", "SIZE", "export"),
        ("bundle-adjust", "confidence_weights", False, "bundle-adjust"),
        ("bundle-adjust", "prefilter_px", 20, "bundle-adjust"),
        ("bundle-adjust", "lr", 0.0003, "bundle-adjust"),
        ("order", "similarity", "descriptor", "order"),
        ("embed", "descriptor", "histogram", "embed"),
        ("embed", "max_keypoints", 8192, "embed"),
    ):
        assert check_hints(command, option_hint(stage, key, value)) == 1
