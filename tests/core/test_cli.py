"""The CLI layer: generated stage options, status, error policy, exit codes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from merg3r_flow.cli.app import build_app, run_cli
from tests.core import toy


def cli(argv: list[str]) -> int:
    return run_cli(build_app(toy.toy_pipeline), argv)


def test_stage_command_options_from_params(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert cli(["a", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in ("--n", "--scale", "--fail", "--no-fail", "--force"):
        assert flag in out
    assert "--device" not in out  # only stages that run torch models take it
    assert "--write-stamp" not in out  # hidden (Make only)
    assert "number of values [default: 4]" in out


def test_run_status_and_noop(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    w = str(tmp_path / "w")
    assert cli(["a", w, "--n", "3"]) == 0
    assert "a: done in" in capsys.readouterr().out
    assert cli(["a", w, "--n", "3"]) == 0
    assert "a: fresh, nothing to do" in capsys.readouterr().out
    assert cli(["status", w, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    # status re-applies the options of the last run: a is fresh as it was run
    assert [(r["stage"], r["state"]) for r in rows] == [
        ("a", "fresh"),
        ("b", "missing"),
        ("c", "missing"),
    ]
    (tmp_path / "w" / "merg3r.yaml").write_text("a:\n  scale: 3.0\n")
    assert cli(["status", w, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["reason"] == "parameters changed: scale: 1.0 -> 3.0"
    # a plain run is compared with what it is given: n falls back to its default
    assert cli(["a", w]) == 0
    assert "parameters changed: n: 3 -> 4, scale: 1.0 -> 3.0" in capsys.readouterr().out
    assert cli(["status", w]) == 0
    out = capsys.readouterr().out
    assert "missing" in out and "fresh" in out


def test_user_errors_are_one_line_with_exit_2(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    w = tmp_path / "w"
    assert cli(["b", str(w)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: stage 'b' needs the output of 'a'")
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert cli(["a", str(w), "--n", "0"]) == 2
    assert "option --n" in capsys.readouterr().err
    assert cli(["status", str(tmp_path / "nowhere")]) == 2
    assert "no such workspace" in capsys.readouterr().err


def test_verbose_shows_traceback(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert cli(["--verbose", "b", str(tmp_path / "w")]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_usage_errors_exit_non_zero(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["a"]) == 2  # missing WORKSPACE argument
    assert cli(["nosuchcommand"]) == 2


def test_bugs_are_not_swallowed(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="injected"):
        cli(["a", str(tmp_path / "w"), "--fail"])


def test_console_script_exit_codes(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("merg3r")
    ok = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=False)
    assert ok.returncode == 0 and ok.stdout.startswith("merg3r-flow ")
    bad = subprocess.run(
        [str(exe), "status", str(tmp_path / "absent")], capture_output=True, text=True, check=False
    )
    assert bad.returncode == 2 and bad.stderr.startswith("error:")


def test_workspace_that_is_a_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    f = tmp_path / "afile"
    f.write_text("x")
    assert cli(["a", str(f)]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err


def test_status_verify_detects_same_size_corruption(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    w = tmp_path / "w"
    assert cli(["a", str(w)]) == 0
    kept = w / "a" / "values.zarr" / "values" / "zarr.json"
    text, times = kept.read_text(), kept.stat()
    kept.write_text(text.replace('"float32"', '"float3X"'))  # same size, other bytes
    capsys.readouterr()
    assert cli(["status", str(w), "--json"]) == 0  # a newer modification time: rehashed
    row = json.loads(capsys.readouterr().out)[0]
    assert (row["state"], row["reason"]) == ("stale", "output values.zarr was modified")
    os.utime(kept, ns=(times.st_atime_ns, times.st_mtime_ns))  # the edit hides its time
    assert cli(["status", str(w), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["state"] == "fresh"
    assert cli(["status", str(w), "--json", "--verify"]) == 0  # only rehashing sees it
    row = json.loads(capsys.readouterr().out)[0]
    assert (row["state"], row["reason"]) == ("stale", "output values.zarr was modified")


def test_every_workspace_command_takes_the_workspace_either_way(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """One grammar: ``CMD W`` and ``CMD -w W`` (``--workspace W``) are the same command."""
    w = str(tmp_path / "w")
    assert cli(["a", "-w", w, "--n", "3"]) == 0
    assert "a: done in" in capsys.readouterr().out
    assert cli(["a", w, "--n", "3"]) == 0  # the same workspace: fresh
    assert "a: fresh, nothing to do" in capsys.readouterr().out
    assert cli(["a", "--workspace", w, "--n", "3", "--force"]) == 0
    assert "a: done in" in capsys.readouterr().out
    assert cli(["status", "-w", w, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["state"] == "fresh"
    assert cli(["inspect", "-w", w, "a", "--json"]) == 0  # the stage stays the argument
    assert [s["stage"] for s in json.loads(capsys.readouterr().out)["stages"]] == ["a"]
    for argv in (["a"], ["status"], ["inspect"], ["report"], ["view"], ["eval", "-r", w]):
        assert cli(argv) == 2, argv
        err = capsys.readouterr().err
        assert "no workspace given" in err and "-w W" in err, (argv, err)
    assert cli(["a", w, "-w", str(tmp_path / "other")]) == 2
    assert "two workspaces given" in capsys.readouterr().err
    # every command that works on a workspace offers -w in its help
    for command in ("a", "status", "inspect", "report", "view", "eval", "run"):
        assert cli([command, "--help"]) == 0
        assert "--workspace" in capsys.readouterr().out, command
