"""`merg3r slurm submit|status`: rendering, planning and recording (everywhere, fast, with fake
sbatch/squeue), and a real single-node SLURM run (root with apt: installs slurm-wlm and munge
when missing, starts the daemons, runs a tiny scene, checks the result, stops the daemons)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pydantic import BaseModel, ConfigDict

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.pipeline import Pipeline, StageContext, StageResult, StageSpec, default_pipeline
from tests.conftest import tiny_turntable

MERG3R = Path(sys.executable).with_name("merg3r")
CONFIG = """\
embed:
  descriptor: histogram
  features: sift
partition:
  subset_size: 6
  overlap: 2
infer-subset:
  backend: simulated
"""


def short_pipeline() -> Pipeline:
    """The default pipeline up to match (the fast tests skip the slower later stages; the tail
    job still has several stages, one of which, match, runs models)."""
    stages = default_pipeline().stages
    return Pipeline(stages[: [s.name for s in stages].index("match") + 1])


def cli(*argv: object, pipeline: Pipeline | None = None) -> int:
    """The CLI in this process, on ``pipeline`` (default: ``short_pipeline()``)."""
    chosen = pipeline or short_pipeline()
    return run_cli(build_app(lambda: chosen), [str(a) for a in argv])


def dataset(out: Path) -> Path:
    """A tiny synthetic scene (12 frames of 64x48) in ``out``; returns its image folder."""
    return tiny_turntable(out) / "images"


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(images, workspace) with every stage of ``short_pipeline()`` fresh."""
    root = tmp_path_factory.mktemp("slurm_scene")
    images = dataset(root / "data")
    w = root / "w"
    w.mkdir()
    (w / "merg3r.yaml").write_text(CONFIG)
    assert cli("embed", w, "--images", images) == 0
    for stage in short_pipeline().names[1:]:
        assert cli(stage, w) == 0, stage
    return images, w


@pytest.fixture()
def ws(scene: tuple[Path, Path], tmp_path: Path) -> Path:
    """A private copy of the fresh workspace."""
    copy = tmp_path / "w"
    shutil.copytree(scene[1], copy)
    return copy


def sbatch_options(script: str) -> list[str]:
    return [line.split(None, 1)[1] for line in script.splitlines() if line.startswith("#SBATCH ")]


def n_units(w: Path) -> int:
    return len(list((w / "infer-subset").glob("subset_*")))


# --------------------------------------------------------------------------- pure helpers


def test_array_spec_ranges() -> None:
    from merg3r_flow.slurm.scripts import array_spec

    assert array_spec([0, 1, 2]) == "0-2"
    assert array_spec([7, 3]) == "3,7"
    assert array_spec([0, 1, 2, 5, 7, 8, 9], max_parallel=4) == "0-2,5,7-9%4"
    with pytest.raises(ValueError):
        array_spec([])


def test_render_refuses_unknown_placeholders() -> None:
    from merg3r_flow.errors import ConfigError
    from merg3r_flow.slurm.scripts import render

    assert render("a {{ x }} b {{y}}", {"x": "1", "y": "2"}) == "a 1 b 2"
    with pytest.raises(ConfigError, match="unknown placeholder"):
        render("{{ nope }}", {"x": "1"}, where="t.sh.tmpl")


def test_options_are_passed_on_to_the_front_job() -> None:
    from merg3r_flow.slurm.options import make_options

    opts = make_options(
        partition="gpu",
        time="01:00:00",
        mem="16G",
        cpus_per_task=4,
        gpus=1,
        max_parallel=8,
        extra_sbatch=["--qos=high"],
    )
    assert opts.argv() == [
        *("--partition", "gpu", "--time", "01:00:00", "--mem", "16G", "--cpus-per-task", "4"),
        *("--gpus", "1", "--max-parallel", "8", "--extra-sbatch=--qos=high"),
    ]
    assert make_options().argv() == []


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--time", "1h"], "option --time: expected a SLURM time"),
        (["--mem", "lots"], "option --mem: expected a size"),
        (["--gpus", "-1"], "option --gpus"),
        (["--extra-sbatch", "qos=x"], "option --extra-sbatch"),
        (["--merg3r", "/nonexistent/merg3r"], "pass --merg3r PATH"),
    ],
)
def test_bad_options_are_one_line_errors(
    ws: Path, argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli("slurm", "submit", ws, "--dry-run", *argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_missing_workspace_and_missing_sbatch(
    ws: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli("slurm", "submit", tmp_path / "nowhere", "--dry-run") == 2
    assert "pass --images DIR" in capsys.readouterr().err
    assert cli("slurm", "status", tmp_path / "nowhere") == 2
    assert "no such workspace directory" in capsys.readouterr().err
    empty = tmp_path / "bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    assert cli("slurm", "submit", ws) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: sbatch not found on PATH") and "--dry-run" in err


# --------------------------------------------------------------------------- plans (dry run)


def test_everything_fresh_submits_nothing(ws: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("slurm", "submit", ws, "--dry-run") == 0
    assert "nothing to submit" in capsys.readouterr().out
    assert not (ws / "slurm").exists()


def test_only_the_stale_subset_is_resubmitted_without_gres(
    ws: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert n_units(ws) >= 3
    shutil.rmtree(ws / "infer-subset" / "subset_0001" / "prediction.zarr")
    assert cli("slurm", "submit", ws, "--dry-run", "--time", "00:30:00") == 0
    out = capsys.readouterr().out
    assert f"1 of {n_units(ws)} subsets to compute" in out
    assert f"array: sbatch --parsable {ws / 'slurm' / 'array.sh'}" in out
    assert "tail: sbatch --parsable --dependency=afterok:<array job id>" in out
    array = (ws / "slurm" / "array.sh").read_text()
    opts = sbatch_options(array)
    assert "--array=1" in opts and "--time=00:30:00" in opts
    assert not any(o.startswith("--gres") for o in opts)
    assert f"--output={ws / 'slurm' / 'logs' / '%x-%A_%a.out'}" in opts
    assert '"$MERG3R" infer-subset "$W" --subset "$TASK"' in array
    assert f"MERG3R={MERG3R}" in array
    assert not (ws / "slurm" / "jobs.json").exists()  # a dry run records nothing


def test_gpus_render_gres_for_stages_that_run_models(
    ws: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for unit in (0, 2):
        shutil.rmtree(ws / "infer-subset" / f"subset_{unit:04d}" / "prediction.zarr")
    argv = ["--gpus", "1", "--partition", "gpu", "--mem", "16G", "--cpus-per-task", "8"]
    assert cli("slurm", "submit", ws, "--dry-run", "--max-parallel", "2", *argv) == 0
    array = sbatch_options((ws / "slurm" / "array.sh").read_text())
    assert "--array=0,2%2" in array and "--gres=gpu:1" in array
    for opt in ("--partition=gpu", "--mem=16G", "--cpus-per-task=8"):
        assert opt in array
    tail_text = (ws / "slurm" / "tail.sh").read_text()
    # the tail runs match, which uses a device, so it asks for the GPU too
    assert "--gres=gpu:1" in sbatch_options(tail_text)
    stages = short_pipeline().names
    fanned = stages.index("infer-subset")
    run = re.findall(r'^"\$MERG3R" (\S+) "\$W"', tail_text, flags=re.M)
    # the fanned stage (completes its manifest), then the tail, then a status table for the log
    assert run == [*stages[fanned:], "status"]


def test_new_workspace_gets_the_front_job(
    scene: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    images, _w = scene
    w = tmp_path / "new"
    w.mkdir()
    (w / "merg3r.yaml").write_text(CONFIG)
    argv = ["--images", images, "--gpus", "2", "--time", "90", "--extra-sbatch=--qos=low"]
    assert cli("slurm", "submit", w, "--dry-run", *argv) == 0
    out = capsys.readouterr().out
    assert "the front job runs embed, order, partition" in out
    assert "array:" not in out and "tail:" not in out
    front = (w / "slurm" / "front.sh").read_text()
    opts = sbatch_options(front)
    assert "--gres=gpu:2" in opts and "--qos=low" in opts and "--time=90" in opts
    assert f"--output={w / 'slurm' / 'logs' / '%x-%j.out'}" in opts
    run = re.findall(r'^"\$MERG3R" (\S+) "\$W"(.*)$', front, flags=re.M)
    assert [r[0] for r in run] == ["embed", "order", "partition"]
    assert run[0][1] == f" --images {images}"
    last = front.rstrip().splitlines()[-1]
    assert last.startswith('"$MERG3R" slurm submit "$W" --after-front ')
    for part in ("--time 90", "--gpus 2", f"--images {images}", "--extra-sbatch=--qos=low"):
        assert part in last
    # inside a front job whose stages are still stale, the in-job submit refuses
    assert cli("slurm", "submit", w, "--dry-run", "--after-front") == 2
    assert "still not fresh" in capsys.readouterr().err


def test_a_new_tail_stage_joins_the_tail_job(ws: Path, capsys: pytest.CaptureFixture[str]) -> None:
    class NoParams(BaseModel):
        model_config = ConfigDict(extra="forbid")

    def run(ctx: StageContext) -> StageResult:
        (ctx.out_dir / "done.txt").write_text("ok")
        return StageResult(outputs=["done.txt"])

    extra = StageSpec("finish-test", "test stage", NoParams, ("match",), run)
    pipeline = Pipeline((*short_pipeline().stages, extra))
    assert cli("slurm", "submit", ws, "--dry-run", pipeline=pipeline) == 0
    out = capsys.readouterr().out
    assert "0 of" in out and "finish-test" in out
    assert "array:" not in out and "tail: sbatch --parsable " in out  # no array, no dependency
    tail = (ws / "slurm" / "tail.sh").read_text()
    assert tail.rstrip().splitlines()[-3] == '"$MERG3R" finish-test "$W"'


# --------------------------------------------------------------------------- fake sbatch/squeue

FAKE_SBATCH = """#!/bin/bash
n=$(( $(cat "$FAKE_SLURM/next" 2>/dev/null || echo 100) + 1 ))
echo "$n" > "$FAKE_SLURM/next"
echo "$*" >> "$FAKE_SLURM/sbatch.log"
echo "$n"
"""
FAKE_SQUEUE = """#!/bin/bash
cat "$FAKE_SLURM/squeue.txt" 2>/dev/null
"""


@pytest.fixture()
def fake_slurm(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """sbatch and squeue stand-ins first on PATH; sbatch prints ids 101, 102, ..."""
    folder = tmp_path / "fake"
    (folder / "bin").mkdir(parents=True)
    for name, text in (("sbatch", FAKE_SBATCH), ("squeue", FAKE_SQUEUE)):
        (folder / "bin" / name).write_text(text)
        (folder / "bin" / name).chmod(0o755)
    monkeypatch.setenv("PATH", f"{folder / 'bin'}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_SLURM", str(folder))
    return folder


def test_submit_records_jobs_and_wires_the_dependency(
    ws: Path, fake_slurm: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for unit in (1, 2):
        shutil.rmtree(ws / "infer-subset" / f"subset_{unit:04d}" / "prediction.zarr")
    assert cli("slurm", "submit", ws) == 0
    assert "-> job 101" in capsys.readouterr().out
    calls = (fake_slurm / "sbatch.log").read_text().splitlines()
    assert calls == [
        f"--parsable {ws / 'slurm' / 'array.sh'}",
        f"--parsable --dependency=afterok:101 {ws / 'slurm' / 'tail.sh'}",
    ]
    record = json.loads((ws / "slurm" / "jobs.json").read_text())
    assert record["_schema"] == "slurm_jobs"
    array, tail = record["jobs"]
    assert (array["role"], array["job_id"], array["array"], array["units"]) == (
        "array",
        "101",
        "1-2",
        [1, 2],
    )
    assert (tail["role"], tail["job_id"], tail["dependency"]) == ("tail", "102", "afterok:101")

    # while the array is queued, a second submission is refused
    (fake_slurm / "squeue.txt").write_text("101_1|RUNNING\n101_2|PENDING\n102|PENDING\n")
    assert cli("slurm", "submit", ws) == 2
    assert "still queued or running" in capsys.readouterr().err

    # task 2 failed (squeue still remembers it; the task also left its marker)
    (fake_slurm / "squeue.txt").write_text("101_1|COMPLETED\n101_2|FAILED\n102|CANCELLED\n")
    (ws / "slurm" / "failed").mkdir()
    (ws / "slurm" / "failed" / "2.failed").write_text("job 101_2 exited with 1")
    assert cli("infer-subset", ws, "--subset", "1") == 0  # what task 1 did
    capsys.readouterr()
    assert cli("slurm", "status", ws, "--json") == 0
    report = json.loads(capsys.readouterr().out)
    units = {u["index"]: u for u in report["units"]}
    assert units[1]["state"] == "done" and units[1]["job"] == "101_1 COMPLETED"
    assert units[2]["state"] == "failed" and "exited with 1" in units[2]["reason"]
    assert units[0]["state"] == "done" and units[0]["job"] == ""
    assert [j["state"] for j in report["jobs"]] == ["COMPLETED 1, FAILED 1", "CANCELLED"]
    assert {s["stage"]: s["state"] for s in report["stages"]}["infer-subset"] != "fresh"

    # resubmit: only the failed subset; finished jobs (squeue forgot them) do not block
    (fake_slurm / "squeue.txt").write_text("")
    assert cli("slurm", "submit", ws) == 0
    expected = f"1 of {n_units(ws)} subsets to compute (1 failed before)"
    assert expected in capsys.readouterr().out
    assert (fake_slurm / "sbatch.log").read_text().splitlines()[2:] == [
        f"--parsable {ws / 'slurm' / 'array.sh'}",
        f"--parsable --dependency=afterok:103 {ws / 'slurm' / 'tail.sh'}",
    ]
    assert "--array=2" in sbatch_options((ws / "slurm" / "array.sh").read_text())
    assert cli("slurm", "status", ws) == 0
    out = capsys.readouterr().out
    assert "finished" in out and "103" in out


# --------------------------------------------------------------------------- real SLURM

# Array tasks run in parallel (the node has 2 CPUs): tasks that finish together must wait for
# each other on the fanned stage's final lock (merg3r_flow.fanout.FINISH_LOCK_WAIT_S).
MAX_PARALLEL = "3"
WAIT_S = 300.0


def _wait_for_jobs(w: Path, env: dict[str, str], expect_tails: int, logs: object) -> None:
    """Poll squeue until ``expect_tails`` tail jobs are recorded and no recorded job is active."""
    from merg3r_flow.slurm.state import is_active, read_jobs
    from merg3r_flow.workspace import Workspace

    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        records = read_jobs(Workspace(w))
        ids = ",".join(r.job_id for r in records)
        proc = subprocess.run(
            ["squeue", "-h", "-r", "--states=all", "-o", "%i|%T", f"--jobs={ids}"],
            capture_output=True,
            text=True,
            env=env,
            check=False,
        )
        states = dict(line.split("|", 1) for line in proc.stdout.split())
        if any(s in ("FAILED", "CANCELLED", "TIMEOUT", "OUT_OF_MEMORY") for s in states.values()):
            pytest.fail(f"a job failed: {states}\n{logs()}")  # type: ignore[operator]
        tails = [r for r in records if r.role == "tail"]
        if len(tails) >= expect_tails and not any(is_active(r, states) for r in records):
            return
        time.sleep(1.0)
    pytest.fail(f"jobs did not finish within {WAIT_S} s\n{logs()}")  # type: ignore[operator]


@pytest.mark.slow
def test_real_slurm_runs_the_scene(tmp_path: Path) -> None:
    from tests.workflows.slurm_cluster import ClusterUnavailableError, LocalSlurm, ensure_installed

    try:
        ensure_installed()
    except ClusterUnavailableError as exc:
        pytest.skip(str(exc))
    images = dataset(tmp_path / "data")
    w = tmp_path / "w"
    w.mkdir()
    (w / "merg3r.yaml").write_text(CONFIG)
    cluster = LocalSlurm(tmp_path / "slurm")

    def logs() -> str:
        parts = [cluster.logs()]
        for path in sorted((w / "slurm" / "logs").glob("*.out")):
            parts.append(f"--- {path.name}\n{path.read_text()[-3000:]}")
        return "\n".join(parts)

    def merg3r(*argv: object) -> subprocess.CompletedProcess:
        return subprocess.run(
            [str(MERG3R), *map(str, argv)],
            capture_output=True,
            text=True,
            env=cluster.env,
            check=False,
            timeout=120,
        )

    cluster.start()
    try:
        options = ["--time", "00:10:00", "--mem", "500M", "--max-parallel", MAX_PARALLEL]
        sub = merg3r("slurm", "submit", w, "--images", images, *options)
        assert sub.returncode == 0, sub.stderr
        assert "the front job runs embed, order, partition" in sub.stdout
        _wait_for_jobs(w, cluster.env, 1, logs)

        jobs = json.loads((w / "slurm" / "jobs.json").read_text())["jobs"]
        assert [j["role"] for j in jobs] == ["front", "array", "tail"], logs()
        front, array, tail = jobs
        k = n_units(w)
        assert k >= 3 and array["units"] == list(range(k))
        assert array["array"] == f"0-{k - 1}%{MAX_PARALLEL}"
        assert array["parent"] == tail["parent"] == front["job_id"]  # submitted by the front job
        assert tail["dependency"] == f"afterok:{array['job_id']}"
        for i in range(k):
            log = w / "slurm" / "logs" / f"{array['name']}-{array['job_id']}_{i}.out"
            assert log.is_file() and f"infer-subset task {array['job_id']}_{i}" in log.read_text()
        status = merg3r("status", w, "--json")
        assert status.returncode == 0, status.stderr
        states = {r["stage"]: r["state"] for r in json.loads(status.stdout)}
        assert states == dict.fromkeys(default_pipeline().names, "fresh"), status.stdout + logs()
        last = default_pipeline().names[-1]
        outputs = json.loads((w / last / "manifest.json").read_text())["outputs"]
        assert outputs and all((w / last / rel).exists() for rel in outputs)
        report = json.loads(merg3r("slurm", "status", w, "--json").stdout)
        assert [u["state"] for u in report["units"]] == ["done"] * k

        # everything fresh: nothing is submitted
        again = merg3r("slurm", "submit", w, *options)
        assert again.returncode == 0, again.stderr
        assert "nothing to submit" in again.stdout, again.stdout + merg3r("status", w).stdout
        assert len(json.loads((w / "slurm" / "jobs.json").read_text())["jobs"]) == 3

        # one subset lost: only it is resubmitted, and the tail brings the rest up to date
        shutil.rmtree(w / "infer-subset" / "subset_0001" / "prediction.zarr")
        dry = merg3r("slurm", "submit", w, "--dry-run", *options)
        assert f"1 of {k} subsets to compute" in dry.stdout, dry.stderr
        assert f"--array=1%{MAX_PARALLEL}" in sbatch_options((w / "slurm" / "array.sh").read_text())
        sub = merg3r("slurm", "submit", w, *options)
        assert sub.returncode == 0, sub.stderr
        _wait_for_jobs(w, cluster.env, 2, logs)
        jobs = json.loads((w / "slurm" / "jobs.json").read_text())["jobs"]
        assert [j["role"] for j in jobs[3:]] == ["array", "tail"] and jobs[3]["units"] == [1]
        status = merg3r("status", w, "--json")
        assert all(r["state"] == "fresh" for r in json.loads(status.stdout)), status.stdout
    finally:
        cluster.stop()
    assert _daemons_of(cluster.conf) == []


def _daemons_of(conf: Path) -> list[int]:
    """Live slurmctld/slurmd processes started with ``conf``."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            comm = (entry / "comm").read_text().strip()
            cmdline = (entry / "cmdline").read_text().replace("\0", " ")
        except OSError:
            continue
        if comm in ("slurmctld", "slurmd") and str(conf) in cmdline:
            out.append(int(entry.name))
    return out
