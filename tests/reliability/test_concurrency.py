"""Two processes on one workspace, through the CLI (the lock itself: tests/core/test_runner.py).

Runs are held in the middle of a stage deterministically: the crash wrapper of
benchmarks/bench_crash.py stops the process (SIGSTOP) right before it publishes a given
artifact, with the stage's lock held; SIGCONT lets it go on, SIGKILL kills it there.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from benchmarks import bench_crash as bc


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return bc.make_dataset(tmp_path_factory.mktemp("conc") / "data", frames=12)


def _wait_stopped(proc: subprocess.Popen[str], timeout: float = 120.0) -> None:
    """Wait until ``proc`` has stopped itself (state T in /proc)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        state = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        if state == "T":
            return
        time.sleep(0.01)
    raise AssertionError("the run never reached its stop point")


def _merg3r(ws: Path, *args: object) -> tuple[int, str]:
    proc = bc.start_argv(bc.cli_argv(ws, [str(a) for a in args]))
    return bc.finish(proc)


def _one_line(err: str) -> str:
    """The error: one line, the last of stderr (``run`` prints its progress before it)."""
    lines = err.strip().splitlines()
    errors = [line for line in lines if line.startswith("error:")]
    assert errors == lines[-1:], err
    return lines[-1]


def test_second_run_of_a_running_stage_fails_and_the_first_completes(
    images: Path, tmp_path: Path
) -> None:
    ws = tmp_path / "w"
    first = bc.start_argv(
        bc.cli_argv(ws, ["run", str(images), "-w", str(ws), *bc.FAST, "--upto", "partition"]),
        "stop:order/order.parquet",
    )
    try:
        _wait_stopped(first)
        owner = rf"host {socket.gethostname()}, pid {first.pid}"
        # the stage command and a whole `merg3r run`: exit 2, one line naming the holder
        for argv in (("order", ws), ("run", images, "-w", ws, *bc.FAST)):
            code, err = _merg3r(ws, *argv)
            line = _one_line(err)
            assert code == 2, err
            assert "stage 'order' is already running on this workspace" in line
            assert owner in line and "wait for it to finish" in line
        assert not (ws / "order" / "manifest.json").exists()
    finally:
        os.kill(first.pid, signal.SIGCONT)
    code, err = bc.finish(first)
    assert code == 0, err
    assert (ws / "partition" / "manifest.json").is_file()
    assert bc.check_consistent(ws) == []


def test_a_killed_holder_does_not_block_the_next_run(images: Path, tmp_path: Path) -> None:
    ws = tmp_path / "w"
    holder = bc.start_argv(
        bc.cli_argv(ws, ["run", str(images), "-w", str(ws), *bc.FAST, "--upto", "order"]),
        "stop:order/similarity.zarr",
    )
    _wait_stopped(holder)
    bc.kill(holder)  # SIGKILL while it holds the order lock
    assert bc.finish(holder)[0] == -signal.SIGKILL
    lock = ws / "order" / ".lock"
    assert lock.is_file() and json.loads(lock.read_text())["pid"] == holder.pid
    code, err = _merg3r(ws, "run", images, "-w", ws, *bc.FAST, "--upto", "order")
    assert code == 0, err
    assert (ws / "order" / "manifest.json").is_file() and bc.leftovers(ws) == []


def test_array_tasks_of_different_subsets_overlap_without_interfering(
    images: Path, tmp_path: Path
) -> None:
    """One `infer-subset --subset K` task per subset, all held mid-write at once (a job array);
    the same subset a third time is refused; all finish, the stage manifest covers them all."""
    import pyarrow.parquet as pq

    ws = tmp_path / "w"
    code, err = _merg3r(ws, "run", images, "-w", ws, *bc.FAST, "--upto", "partition")
    assert code == 0, err
    count = len(set(pq.read_table(ws / "partition" / "subsets.parquet")["subset_id"].to_pylist()))
    assert count >= 2
    tasks = []
    try:
        for k in range(count):
            argv = ["infer-subset", str(ws), "--subset", str(k), "--backend", "simulated"]
            tasks.append(
                bc.start_argv(
                    bc.cli_argv(ws, argv), f"stop:infer-subset/subset_{k:04d}/prediction.zarr"
                )
            )
        for t in tasks:
            _wait_stopped(t)  # all hold their unit locks, with data written, at the same time
        code, err = _merg3r(ws, "infer-subset", ws, "--subset", 0, "--backend", "simulated")
        assert code == 2, err
        assert "stage 'infer-subset' subset_0000 is already running" in _one_line(err)
    finally:
        for t in tasks:
            os.kill(t.pid, signal.SIGCONT)
    for t in tasks:
        code, err = bc.finish(t)
        assert code == 0, err
    manifest = json.loads((ws / "infer-subset" / "manifest.json").read_text())
    assert sorted(manifest["outputs"]) == [f"subset_{k:04d}/prediction.zarr" for k in range(count)]
    assert bc.check_consistent(ws) == [] and bc.leftovers(ws) == []
