"""SIGKILL `merg3r run` at fixed points, rerun it: it resumes, redoes only what was unfinished,
and ends bitwise equal to an uninterrupted run (benchmarks/bench_crash.py runs many more trials,
at random moments too).

One workspace is killed four times in a row, each rerun resuming where the previous one died:
inside embed (an artifact published, its manifest not written), inside the per-subset fan-out
(subset 0 done, subset 1's prediction fully written but not yet published), from outside while
bundle-adjust runs (Adam), and inside export right before dense.ply is published.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from benchmarks import bench_crash as bc


def _start_with_slow_bundle_adjust(images: Path, ws: Path):
    """A run whose bundle-adjust takes Adam's 300 steps (seconds): the default solver finishes
    this tiny problem in milliseconds, before a signal from outside can land in it. The rerun
    that resumes uses the defaults again."""
    return bc.start_argv([*bc.run_argv(images, ws), "--set", "bundle-adjust.solver=adam"])


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(images, workspace of an uninterrupted run)."""
    base = tmp_path_factory.mktemp("crash")
    images = bc.make_dataset(base / "data", frames=12)
    code, err, _wall = bc.run_to_end(images, base / "reference")
    assert code == 0, err
    return images, base / "reference"


def _killed(proc_code: int) -> bool:
    return proc_code == -signal.SIGKILL


def test_killed_runs_resume_and_match_an_uninterrupted_run(
    scene: tuple[Path, Path], tmp_path: Path
) -> None:
    images, reference = scene
    ws = tmp_path / "w"
    history: dict[str, str] = {}  # every manifest seen so far -> its finished_at

    def after_kill(code: int) -> dict[str, str]:
        assert _killed(code)
        assert bc.check_consistent(ws) == []  # no corrupt artifact under a final name
        now = bc.snapshot(ws)
        assert bc.check_resumed(history, now) == []  # nothing finished earlier was redone
        history.update(now)
        return now

    # 1. inside embed: catalog.parquet published, manifest not yet written
    code, _ = bc.finish(bc.start(images, ws, "after:embed/catalog.parquet"))
    done = after_kill(code)
    assert (ws / "embed" / "catalog.parquet").is_file() and "embed" not in done

    # 2. inside the fan-out: subset 0 finished, subset 1 written but not yet published
    code, _ = bc.finish(bc.start(images, ws, "before:infer-subset/subset_0001/prediction.zarr"))
    done = after_kill(code)
    assert "infer-subset/subset_0000" in done and "infer-subset/subset_0001" not in done
    assert "infer-subset" not in done and "partition" in done
    assert list((ws / "infer-subset" / "subset_0001").glob(".tmp.prediction.zarr.*"))

    # 3. from outside, while bundle-adjust runs (its folder exists, its manifest does not)
    proc = _start_with_slow_bundle_adjust(images, ws)
    while proc.poll() is None and not (ws / "bundle-adjust").is_dir():
        time.sleep(0.002)
    time.sleep(0.3)
    bc.kill(proc)
    code, _ = bc.finish(proc)
    done = after_kill(code)
    assert "track" in done and "bundle-adjust" not in done

    # 4. inside export, right before dense.ply is published
    code, _ = bc.finish(bc.start(images, ws, "before:export/dense.ply"))
    done = after_kill(code)
    assert "bundle-adjust" in done and "export" not in done

    code, err, _wall = bc.run_to_end(images, ws)
    assert code == 0, err
    assert bc.check_resumed(history, bc.snapshot(ws)) == []
    assert bc.leftovers(ws) == []
    assert bc.compare_outputs(ws, reference) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_an_interrupted_run_exits_130_says_so_and_resumes(
    scene: tuple[Path, Path], tmp_path: Path, sig: signal.Signals
) -> None:
    """Ctrl-C (SIGINT) or SIGTERM (a SLURM time limit) while bundle-adjust runs: exit code 130
    (never 0: Make, scripts and SLURM must see a failure), one line saying that a rerun resumes,
    no traceback, a consistent workspace; the rerun finishes the remaining stages only."""
    import os

    images, reference = scene
    ws = tmp_path / "w"
    proc = _start_with_slow_bundle_adjust(images, ws)
    while proc.poll() is None and not (ws / "bundle-adjust").is_dir():
        time.sleep(0.002)
    time.sleep(0.3)
    os.kill(proc.pid, sig)  # the run itself, as a terminal's Ctrl-C or SLURM would
    code, err = bc.finish(proc)
    assert code == 130, err
    assert "interrupted: " in err and "rerun the same command to resume" in err
    assert "Traceback" not in err
    assert bc.check_consistent(ws) == []
    done = bc.snapshot(ws)
    assert "track" in done and "bundle-adjust" not in done
    code, err, _wall = bc.run_to_end(images, ws)
    assert code == 0, err
    assert bc.check_resumed(done, bc.snapshot(ws)) == []
    assert bc.compare_outputs(ws, reference) == []


def test_compare_outputs_sees_a_changed_artifact(scene: tuple[Path, Path], tmp_path: Path) -> None:
    """The comparison itself can fail: a manifest whose output hash differs is reported."""
    import json
    import shutil

    _images, reference = scene
    copy = tmp_path / "copy"
    shutil.copytree(reference, copy)
    assert bc.compare_outputs(copy, reference) == []
    path = copy / "track" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["outputs"]["tracks.parquet"]["hash"] = "b2:00"
    path.write_text(json.dumps(manifest))
    assert bc.compare_outputs(copy, reference) == [
        "track/tracks.parquet: differs from the uninterrupted run"
    ]
    # the one tolerant output: only its wall time may differ
    stats = copy / "bundle-adjust" / "stats.json"
    doc = json.loads(stats.read_text())
    doc["wall_time_s"] += 1.0
    stats.write_text(json.dumps(doc))
    bm = copy / "bundle-adjust" / "manifest.json"
    manifest = json.loads(bm.read_text())
    manifest["outputs"]["stats.json"]["hash"] = "b2:01"
    bm.write_text(json.dumps(manifest))
    assert len(bc.compare_outputs(copy, reference)) == 1  # still only the track difference
    doc["images"] += 1
    stats.write_text(json.dumps(doc))
    assert "bundle-adjust/stats.json: differs from the uninterrupted run" in bc.compare_outputs(
        copy, reference
    )


def test_rerun_removes_temporaries_whose_pid_is_alive(
    scene: tuple[Path, Path], tmp_path: Path
) -> None:
    """A killed writer's temporary is removed by the next run of its stage (or subset) even when
    its pid now names a live process (pid reuse; a process on another node of a shared file
    system): the stage's lock, not a pid, tells that its writer is gone."""
    import os
    import shutil

    _images, reference = scene
    ws = tmp_path / "w"
    shutil.copytree(reference, ws)
    stale = [
        ws / "track" / f".tmp.tracks.parquet.{os.getpid()}.0",  # a live pid: this test's
        ws / "infer-subset" / "subset_0000" / ".tmp.prediction.zarr.1.7",  # pid 1: always alive
    ]
    for path in stale:
        path.mkdir()
        (path / "zarr.json").write_text("{}")
    for args in (
        ["track", str(ws), "--force"],
        ["infer-subset", str(ws), "--backend", "simulated", "--subset", "0", "--force"],
        ["infer-subset", str(ws), "--backend", "simulated"],  # the stage's manifest
    ):
        code, err = bc.finish(bc.start_argv(bc.cli_argv(ws, args)))
        assert code == 0, err
    assert not any(path.exists() for path in stale)
    assert bc.leftovers(ws) == []
    assert bc.compare_outputs(ws, reference) == []


def test_an_interrupt_that_a_library_swallows_still_stops_the_run(
    scene: tuple[Path, Path], tmp_path: Path
) -> None:
    """A Ctrl-C whose KeyboardInterrupt is swallowed (here inside embed, right before its
    catalog is published, as a library callback or a finalizer may): embed finishes whole, the
    run stops before the next stage with exit code 130 and its one line, and the rerun goes on
    from there."""
    images, reference = scene
    ws = tmp_path / "w"
    code, err = bc.finish(bc.start(images, ws, "swallow:embed/catalog.parquet"))
    assert code == 130, err
    assert "interrupted: " in err and "Traceback" not in err
    assert bc.check_consistent(ws) == []
    done = bc.snapshot(ws)
    assert "embed" in done and "order" not in done
    code, err, _wall = bc.run_to_end(images, ws)
    assert code == 0, err
    assert bc.check_resumed(done, bc.snapshot(ws)) == []
    assert bc.compare_outputs(ws, reference) == []
