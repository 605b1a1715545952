"""Worker-process helpers (:mod:`merg3r_flow.workers`)."""

from __future__ import annotations

import multiprocessing
import sys
from pathlib import Path

import pytest

from merg3r_flow.workers import main_module_hidden


def _main_was_run_again() -> bool:
    """In a spawned child: whether multiprocessing ran the parent's main script here."""
    return bool(getattr(sys.modules["__main__"], "RAN_AGAIN", False))


def test_spawned_child_skips_the_main_module_inside_the_block_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A process spawned inside the block does not run the parent's main script again (for
    ``merg3r`` that is the whole CLI), one spawned outside does; the main module's attributes
    are back afterwards."""
    script = tmp_path / "main_script.py"
    script.write_text("RAN_AGAIN = True\n")
    main = sys.modules["__main__"]
    monkeypatch.setattr(main, "__file__", str(script), raising=False)
    monkeypatch.setattr(main, "__spec__", None)  # a script's main module, as merg3r's
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        assert pool.apply(_main_was_run_again) is True
    with main_module_hidden():
        assert getattr(main, "__file__", None) is None and main.__spec__ is None
        with ctx.Pool(1) as pool:
            assert pool.apply(_main_was_run_again) is False
    assert main.__file__ == str(script) and main.__spec__ is None
