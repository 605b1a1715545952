"""Shared fixtures: the optional ../shared/data datasets and scratch workspaces."""

from __future__ import annotations

import contextlib
import fcntl
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@contextlib.contextmanager
def apt_lock() -> Iterator[None]:
    """Held around a test's ``apt-get`` install: the test processes of a parallel run (pytest
    -n) take turns instead of failing on dpkg's lock."""
    with open(Path(tempfile.gettempdir()) / "merg3r-tests-apt.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; skips the test when it is absent (a user's fresh clone)."""
    if not (SHARED_DATA / "README.md").is_file():
        pytest.skip("../shared/data is absent")
    return SHARED_DATA


@pytest.fixture()
def tiny_dinov2(tmp_path: Path) -> Path:
    """A randomly-initialised 2-layer DINOv2 (hidden 32, 56 px input) saved to a folder."""
    transformers = pytest.importorskip("transformers")
    import torch

    torch.manual_seed(0)
    config = transformers.Dinov2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=64,
        image_size=56,
        patch_size=14,
    )
    folder = tmp_path / "dino tiny"
    transformers.Dinov2Model(config).save_pretrained(folder)
    return folder


def tiny_turntable(out: Path) -> Path:
    """Render the project's smallest test scene into ``out`` (12 turntable frames of 64x48,
    seed 3) and return ``out``: the scene of the Make and SLURM workflow tests."""
    from merg3r_flow.synth import SynthOptions, generate

    options = SynthOptions(
        scene="turntable", num_frames=12, width=64, height=48, texture_size=32,
        cloud_points=2000, seed=3,
    )  # fmt: skip
    generate(options, out)
    return out


def small_room(out: Path, frames: int, seed: int, tiling: str = "cells") -> Path:
    """Render a 160x120 room (texture 128) of ``frames`` frames into ``out`` (``tiling``: the
    synthetic textures' ``texture_tiling``; "mirrored" is the renderer before 5be7a13);
    returns ``out``."""
    from merg3r_flow.synth import SynthOptions, generate

    options = SynthOptions(
        scene="room", num_frames=frames, width=160, height=120, texture_size=128, seed=seed,
        texture_tiling=tiling,
    )  # fmt: skip
    generate(options, out)
    return out


#: test files that take minutes (measured: `pytest --durations`), scheduled first so that the
#: parallel run does not end with one of them alone on a core; only the order changes, so a
#: stale entry costs nothing
HEAVY_FIRST = (
    "tests/core/test_make.py",
    "tests/reliability/test_interrupt_workers.py",
    "tests/reliability/test_bad_inputs.py",
    "tests/stages/test_shared_features.py",
    "tests/stages/test_align_stage.py",
    "tests/workflows/test_slurm.py",
    "tests/mvs/test_dense_cli.py",
    "tests/reliability/test_crash_resume.py",
    "tests/core/test_run_pipeline.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}

    def key(item: pytest.Item) -> int:
        path = Path(str(item.path)).resolve()
        try:
            rel = path.relative_to(REPO_ROOT).as_posix()
        except ValueError:
            return len(rank)
        return rank.get(rel, len(rank))

    items.sort(key=key)  # stable: the rest keep their order
