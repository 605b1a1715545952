"""The synthetic workspace shared by the export tests (built once per session)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.export.scene import make_scene


@pytest.fixture(scope="session")
def export_scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(dataset, workspace through ``track``); tests copy the workspace before changing it."""
    return make_scene(tmp_path_factory.mktemp("export_scene"))


@pytest.fixture()
def workspace(export_scene: tuple[Path, Path], tmp_path: Path) -> tuple[Path, Path]:
    """A private copy of the exported scene: (dataset, workspace)."""
    data, src = export_scene
    w = tmp_path / "w"
    shutil.copytree(src, w)
    return data, w
