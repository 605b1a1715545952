"""What was submitted and where it stands: ``W/slurm/jobs.json``, squeue, per-unit state.

The record lists every job ever submitted for the workspace (role, id, array spec, units,
dependency, stages). SLURM accounting may be off, so live states come from ``squeue`` (which
also lists jobs that ended within the controller's ``MinJobAge``); a recorded job it no longer
lists is "finished", and what it achieved is read from the workspace: each unit of the fanned
stage is done (fresh), failed (its array task left ``W/slurm/failed/N.failed`` or squeue says it
failed) or stale (with the reason).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict

from merg3r_flow.pipeline import StageContext, StageSpec
from merg3r_flow.schemas.base import JsonSchema
from merg3r_flow.store import read_json, write_json
from merg3r_flow.workspace import Workspace

Role = Literal["front", "array", "tail"]
ACTIVE = frozenset(
    {"PENDING", "CONFIGURING", "RUNNING", "COMPLETING", "SUSPENDED", "REQUEUED", "RESIZING"}
)
FAILED = frozenset(
    {"FAILED", "TIMEOUT", "OUT_OF_MEMORY", "NODE_FAIL", "CANCELLED", "BOOT_FAIL", "DEADLINE"}
)


class JobRecord(BaseModel):
    """One submitted job.

    Attributes:
        role: front, array or tail.
        job_id: the SLURM job id (of the whole array for an array job).
        name: the job name (``%x`` of the log files).
        script: the rendered script, relative to the workspace.
        stages: the stages the job runs, in order.
        array: the ``--array`` spec of an array job.
        units: the unit indices of an array job.
        dependency: the ``--dependency`` it was submitted with.
        parent: the job that submitted it (the front job), when submitted from inside a job.
        submitted_at: when (UTC).
    """

    model_config = ConfigDict(extra="forbid")

    role: Role
    job_id: str
    name: str
    script: str
    stages: list[str]
    array: str | None = None
    units: list[int] | None = None
    dependency: str | None = None
    parent: str | None = None
    submitted_at: datetime


class SlurmJobs(JsonSchema):
    """``W/slurm/jobs.json``: every job submitted for the workspace, oldest first."""

    SCHEMA_NAME: ClassVar[str] = "slurm_jobs"
    SCHEMA_VERSION: ClassVar[int] = 1

    jobs: list[JobRecord]


def slurm_dir(ws: Workspace) -> Path:
    """``W/slurm``: rendered scripts, ``jobs.json``, ``logs/`` and ``failed/``."""
    return ws.root / "slurm"


def jobs_path(ws: Workspace) -> Path:
    return slurm_dir(ws) / "jobs.json"


def failed_marker(ws: Workspace, index: int) -> Path:
    """The file a failed array task leaves (see ``workflows/slurm/array.sh.tmpl``)."""
    return slurm_dir(ws) / "failed" / f"{index}.failed"


def read_jobs(ws: Workspace) -> list[JobRecord]:
    """The recorded jobs (empty when nothing was submitted)."""
    path = jobs_path(ws)
    return read_json(path, SlurmJobs).jobs if path.is_file() else []


@contextlib.contextmanager
def _record_lock(ws: Workspace) -> Iterator[None]:
    path = slurm_dir(ws) / ".jobs.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # short critical section: wait for the other writer
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def append_job(ws: Workspace, record: JobRecord) -> None:
    """Add one job to ``jobs.json`` (read-modify-write under a lock, atomic write)."""
    with _record_lock(ws):
        write_json(jobs_path(ws), SlurmJobs(jobs=[*read_jobs(ws), record]))


# --------------------------------------------------------------------------- scheduler


def slurm_env() -> dict[str, str]:
    """The environment for sbatch/squeue: this one without the ``SLURM_*`` variables of an
    enclosing job (which would leak into the jobs it submits), ``SLURM_CONF`` kept."""
    return {k: v for k, v in os.environ.items() if not k.startswith("SLURM_") or k == "SLURM_CONF"}


def scheduler_states(job_ids: Sequence[str]) -> dict[str, str] | None:
    """Live states of jobs and array tasks from squeue (``'12' -> 'RUNNING'``,
    ``'13_2' -> 'COMPLETED'``); jobs squeue no longer knows are absent. None when squeue is
    missing or fails (no controller reachable)."""
    if shutil.which("squeue") is None:
        return None
    if not job_ids:
        return {}
    argv = ["squeue", "-h", "-r", "--states=all", "-o", "%i|%T", f"--jobs={','.join(job_ids)}"]
    try:
        proc = subprocess.run(
            argv, capture_output=True, text=True, timeout=60, check=False, env=slurm_env()
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if proc.returncode != 0:
        if "Invalid job id" in proc.stderr:
            return {}  # every one of them has left the controller's memory
        return None
    states: dict[str, str] = {}
    for line in proc.stdout.splitlines():
        job, _sep, state = line.strip().partition("|")
        if job:
            states[job] = state.strip()
    return states


def job_state(record: JobRecord, states: dict[str, str] | None) -> str:
    """One word (or a count per state for an array) for a recorded job."""
    if states is None:
        return "unknown"
    if record.role != "array":
        return states.get(record.job_id, "finished")
    tasks = task_states(record, states)
    if not tasks:
        return "finished"
    counts: dict[str, int] = {}
    for state in tasks.values():
        counts[state] = counts.get(state, 0) + 1
    return ", ".join(f"{state} {n}" for state, n in sorted(counts.items()))


def task_states(record: JobRecord, states: dict[str, str]) -> dict[int, str]:
    """Array task index -> state, for the tasks squeue still lists."""
    prefix = f"{record.job_id}_"
    out = {}
    for job, state in states.items():
        if job.startswith(prefix) and job[len(prefix) :].isdigit():
            out[int(job[len(prefix) :])] = state
    return out


def is_active(record: JobRecord, states: dict[str, str]) -> bool:
    """Whether the job (or any task of the array) is queued or running."""
    if record.role == "array":
        return any(s in ACTIVE for s in task_states(record, states).values()) or any(
            s in ACTIVE for j, s in states.items() if j.startswith(f"{record.job_id}_[")
        )
    return states.get(record.job_id) in ACTIVE


# --------------------------------------------------------------------------- units


@dataclass(frozen=True)
class UnitStatus:
    """One unit of the fanned stage: done, stale (never run, or inputs changed) or failed.

    Attributes:
        index: the unit index (the array task id).
        name: its directory, e.g. ``subset_0003``.
        state: done, stale or failed.
        reason: why it is not done ('' when done).
        job: the latest recorded array task that computed it and its live state, if known.
    """

    index: int
    name: str
    state: Literal["done", "stale", "failed"]
    reason: str
    job: str = ""


def unit_statuses(
    ws: Workspace,
    spec: StageSpec,
    jobs: Sequence[JobRecord] = (),
    states: dict[str, str] | None = None,
) -> list[UnitStatus]:
    """State of every unit of the fanned stage ``spec`` from the workspace (and the scheduler).

    The units are listed by the stage itself (``spec.units``), from its upstream artifacts, so
    this needs the upstream stages to have run. Parameters resolve as the array tasks resolve
    them: defaults < the workspace configuration file.
    """
    from merg3r_flow.config import params_dict
    from merg3r_flow.fanout import unit_state
    from merg3r_flow.params import resolve_stage_params

    assert spec.units is not None
    params = resolve_stage_params(ws, spec)
    ctx = StageContext(
        workspace=ws,
        params=params,
        out_dir=ws.stage_dir(spec.name),
        inputs={up: ws.stage_dir(up) for up in spec.upstream},
    )
    current = params_dict(params)
    latest: dict[int, tuple[JobRecord, str]] = {}
    for record in jobs:
        if record.role == "array" and record.units:
            for index in record.units:
                task = f"{record.job_id}_{index}"
                latest[index] = (record, (states or {}).get(task, ""))
    out = []
    for unit in spec.units(ctx):
        why = unit_state(ws, spec.name, unit, current, spec)
        record, live = latest.get(unit.index, (None, ""))
        job = ""
        if record is not None:
            job = f"{record.job_id}_{unit.index}" + (f" {live}" if live else "")
        if why is None:
            out.append(UnitStatus(unit.index, unit.name, "done", "", job))
            continue
        marker = failed_marker(ws, unit.index)
        if live in FAILED or (marker.is_file() and live not in ACTIVE):
            detail = marker.read_text().strip() if marker.is_file() else f"task {live}"
            out.append(UnitStatus(unit.index, unit.name, "failed", f"{detail}; {why}", job))
        else:
            out.append(UnitStatus(unit.index, unit.name, "stale", why, job))
    return out
