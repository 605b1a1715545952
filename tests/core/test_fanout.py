"""Fanned-out stages: per-unit manifests and staleness, selection, failures, worker processes."""

from __future__ import annotations

from pathlib import Path

import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.errors import StageError
from merg3r_flow.runner import run_stage
from merg3r_flow.staleness import pipeline_status
from merg3r_flow.workspace import Workspace
from tests.core import toy


@pytest.fixture()
def ws(tmp_path: Path) -> Workspace:
    toy.CALLS.clear()
    w = Workspace(tmp_path / "w")
    run_stage(w, toy.fanned_pipeline(), "a", {"n": 4})
    return w


def _d_calls() -> list[str]:
    return sorted(c for c in toy.CALLS if c.startswith("d"))


def test_all_units_then_noop(ws: Workspace) -> None:
    pipe = toy.fanned_pipeline()
    out = run_stage(ws, pipe, "d")
    assert out.ran and _d_calls() == ["d0", "d1", "d2", "d3"]
    assert set(out.manifest.outputs) == {f"part_{i:04d}/value.txt" for i in range(4)}
    assert out.manifest.summary == {"parts": 4, "values": 4}
    assert (ws.stage_dir("d", "part_0002") / "value.txt").read_text() == "4.0"
    assert {s.stage: s.state for s in pipeline_status(ws, pipe)} == {"a": "fresh", "d": "fresh"}
    toy.CALLS.clear()
    assert not run_stage(ws, pipe, "d").ran and toy.CALLS == []


def test_only_stale_units_rerun(ws: Workspace) -> None:
    pipe = toy.fanned_pipeline()
    run_stage(ws, pipe, "d")
    toy.CALLS.clear()
    (ws.stage_dir("d", "part_0001") / "value.txt").unlink()
    assert pipeline_status(ws, pipe)[1].state == "stale"
    run_stage(ws, pipe, "d")
    assert _d_calls() == ["d1"]
    # upstream changes one unit's input (n grows: values 0..4): only the new unit runs
    toy.CALLS.clear()
    run_stage(ws, pipe, "a", {"n": 5})
    out = run_stage(ws, pipe, "d")
    assert _d_calls() == ["d4"] and len(out.manifest.outputs) == 5
    # a parameter change makes every unit stale
    toy.CALLS.clear()
    run_stage(ws, pipe, "d", {"factor": 3.0})
    assert len(_d_calls()) == 5


def test_selected_units_and_incomplete_stage(ws: Workspace) -> None:
    pipe = toy.fanned_pipeline()
    out = run_stage(ws, pipe, "d", select=[2])
    assert _d_calls() == ["d2"] and out.reason == "1 of 4 parts done"
    assert not ws.manifest_path("d").exists()  # written when every unit is done
    assert pipeline_status(ws, pipe)[1].state == "missing"
    out = run_stage(ws, pipe, "d", select=[0, 1, 3])
    assert ws.manifest_path("d").exists() and out.reason == "3 of 4 parts ran"
    with pytest.raises(StageError, match=r"part 9 does not exist: this workspace has 4 parts"):
        run_stage(ws, pipe, "d", select=[9])


def test_failed_unit_is_reported_and_others_finish(ws: Workspace) -> None:
    pipe = toy.fanned_pipeline()
    with pytest.raises(
        StageError,
        match=r"1 of 4 parts failed \(part_0002: RuntimeError: "
        r"injected failure in unit 2\); the others are done",
    ):
        run_stage(ws, pipe, "d", {"fail_unit": 2})
    assert _d_calls() == ["d0", "d1", "d2", "d3"]
    assert not ws.manifest_path("d").exists()
    assert not ws.manifest_path("d", "part_0002").exists()
    assert ws.manifest_path("d", "part_0003").exists()


def test_one_worker_process_per_device(
    ws: Workspace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = tmp_path / "units.log"
    monkeypatch.setenv("TOY_UNIT_LOG", str(log))
    out = run_stage(ws, toy.fanned_pipeline(), "d", devices=["cpu", "cpu:1"])
    rows = [line.split() for line in log.read_text().splitlines()]
    assert sorted(int(r[0]) for r in rows) == [0, 1, 2, 3]  # each unit exactly once
    assert {r[2] for r in rows} <= {"cpu", "cpu:1"}
    assert all(int(r[1]) != __import__("os").getpid() for r in rows)  # in worker processes
    assert out.manifest.device == "cpu,cpu:1"


def test_cli_selection_and_slurm_array_task(
    ws: Workspace, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    app = build_app(toy.fanned_pipeline)
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "3")
    assert run_cli(app, ["d", str(ws.root)]) == 0
    assert _d_calls() == ["d3"]
    monkeypatch.delenv("SLURM_ARRAY_TASK_ID")
    assert run_cli(app, ["d", str(ws.root), "--part", "0,1"]) == 0
    assert run_cli(app, ["d", str(ws.root), "--part", "x"]) == 2
    assert "expected K, K,L,... or 'all'" in capsys.readouterr().err
    assert run_cli(app, ["d", str(ws.root), "--part", "all"]) == 0
    assert _d_calls() == ["d0", "d1", "d2", "d3"]


def test_worker_processes_end_with_a_killed_parent(tmp_path: Path) -> None:
    """SIGKILL of the process that fans units out over devices (the OOM killer, a node's
    scheduler) takes its worker processes with it, running or idle, instead of leaving them
    computing for nobody or waiting forever on their task queue."""
    import os
    import signal
    import subprocess
    import sys
    import time

    log = tmp_path / "units.log"
    script = (
        "from pathlib import Path\n"
        "from merg3r_flow.runner import run_stage\n"
        "from merg3r_flow.workspace import Workspace\n"
        "from tests.core import toy\n"
        f"w = Workspace(Path({str(tmp_path / 'w')!r}))\n"
        "run_stage(w, toy.fanned_pipeline(), 'a', {'n': 4})\n"
        "run_stage(w, toy.fanned_pipeline(), 'd', devices=['cpu', 'cpu:1'])\n"
    )
    env = {**os.environ, "TOY_UNIT_LOG": str(log), "TOY_UNIT_SLEEP": "60"}
    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=root, env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if log.exists() and len(log.read_text().splitlines()) >= 2:
                break
            time.sleep(0.1)
        workers = [int(line.split()[1]) for line in log.read_text().splitlines()]
        assert len(workers) == 2 and parent.pid not in workers
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()

    def alive(pid: int) -> bool:
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split(") ")[-1][0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 10  # well before the units' 60 s
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p in workers if alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"worker processes {left} outlived their killed parent"
