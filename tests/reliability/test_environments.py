"""Hostile environments: a full disk and a read-only workspace give one line naming the path
and the fix, exit code 2, no traceback, and a workspace that a later run resumes from."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.pipeline import default_pipeline


def cli(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str]:
    capsys.readouterr()
    code = run_cli(build_app(default_pipeline), [str(a) for a in argv])
    return code, capsys.readouterr().err


@pytest.fixture()
def front(tmp_path: Path) -> Path:
    """A workspace with embed done on a tiny synthetic scene."""
    from merg3r_flow.synth import SynthOptions, generate

    data = tmp_path / "data"
    generate(SynthOptions(scene="room", num_frames=10, width=96, height=72), data)
    w = tmp_path / "w"
    argv = ("--images", data / "images", "--descriptor", "histogram", "--features", "sift")
    assert run_cli(build_app(default_pipeline), ["embed", str(w), *map(str, argv)]) == 0
    return w


def test_a_full_disk_is_one_line_and_the_rerun_resumes(
    front: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import pyarrow.parquet as pq

    real = pq.write_table

    def full(table, where, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(where))

    monkeypatch.setattr(pq, "write_table", full)
    code, err = cli(capsys, "order", front)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err
    assert "no space left on the device" in lines[0] and str(front / "order") in lines[0]
    assert not (front / "order" / "manifest.json").exists()
    assert not [p for p in (front / "order").iterdir() if p.name.startswith(".tmp")]
    monkeypatch.setattr(pq, "write_table", real)
    code, _err = cli(capsys, "order", front)
    assert code == 0 and (front / "order" / "manifest.json").is_file()


def test_a_read_only_workspace_runs_fresh_stages_and_names_the_first_write(
    front: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A no-op on fresh stages succeeds (locks are opened read-only); the first stage that
    must write fails with the path and the fix."""
    real_open, real_utime = os.open, os.utime
    root = str(front)

    def read_only_open(path, flags, *args, **kwargs):
        writes = flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT)
        if str(path).startswith(root) and writes:
            raise PermissionError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, flags, *args, **kwargs)

    def read_only_utime(path, *args, **kwargs):
        if str(path).startswith(root):
            raise PermissionError(errno.EROFS, "Read-only file system", str(path))
        return real_utime(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", read_only_open)
    monkeypatch.setattr(os, "utime", read_only_utime)
    monkeypatch.setattr("builtins.open", _read_only_builtin_open(root))
    data = front.parent / "data" / "images"
    argv = ("--images", data, "--descriptor", "histogram", "--features", "sift")
    code, err = cli(capsys, "embed", front, *argv)
    assert code == 0, err  # fresh: nothing to write
    code, err = cli(capsys, "order", front)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "cannot be written" in lines[0] and root in lines[0]


def _read_only_builtin_open(root: str):
    import builtins

    real = builtins.open

    def fake(file, mode="r", *args, **kwargs):
        if str(file).startswith(root) and any(c in mode for c in "wax+"):
            raise PermissionError(errno.EROFS, "Read-only file system", str(file))
        return real(file, mode, *args, **kwargs)

    return fake
