"""Plan a submission from the workspace's state, render its scripts, and submit them with sbatch.

The pipeline is split around its first fanned-out stage (``StageSpec.units``): the front is every
stage before it, the tail every stage after it; nothing is hard-coded, so new stages join the
front or the tail by their place in ``default_pipeline()``.

- The front stages are not all fresh: submit the front job only; its last step runs
  ``merg3r slurm submit W --after-front`` inside the job, which plans again (now the units are
  known) and submits the rest.
- They are fresh: submit an array job over the units that are not done (none: no array), and the
  tail job, with ``--dependency=afterok:<array>``, when a unit, the fanned stage or a tail stage
  is not fresh. Everything fresh: nothing is submitted.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from merg3r_flow.errors import InputError, StageError, UserError
from merg3r_flow.pipeline import Pipeline, StageSpec
from merg3r_flow.slurm.options import SlurmOptions
from merg3r_flow.slurm.scripts import (
    array_spec,
    job_name,
    render_job,
    sbatch_lines,
    stage_command,
)
from merg3r_flow.slurm.state import (
    JobRecord,
    Role,
    UnitStatus,
    append_job,
    is_active,
    read_jobs,
    scheduler_states,
    slurm_dir,
    slurm_env,
    unit_statuses,
)
from merg3r_flow.workspace import Workspace

Echo = Callable[[str], None]
IMAGES_FIELD = "images"


class SlurmError(UserError):
    """sbatch refused a job, or an earlier submission is still queued or running."""


@dataclass(frozen=True)
class PipelineSplit:
    """The stages of the front job, the fanned-out (array) stage, and the tail job's stages."""

    front: tuple[StageSpec, ...]
    fanned: StageSpec
    tail: tuple[StageSpec, ...]


def split_pipeline(pipeline: Pipeline) -> PipelineSplit:
    """Split ``pipeline`` around its first fanned-out stage."""
    for i, spec in enumerate(pipeline.stages):
        if spec.fanned:
            return PipelineSplit(pipeline.stages[:i], spec, pipeline.stages[i + 1 :])
    raise StageError("this pipeline has no fanned-out stage: there is nothing to run as an array")


@dataclass(frozen=True)
class JobPlan:
    """One job to submit.

    Attributes:
        role: front, array or tail.
        name: the job name.
        stages: the stages it runs, in order.
        script: where its rendered script goes (``W/slurm/<role>.sh``).
        text: the rendered script.
        array: the ``--array`` spec (array job only).
        units: the unit indices of the array.
        after: the role of the job of this plan it waits for (``afterok``), if any.
    """

    role: Role
    name: str
    stages: tuple[str, ...]
    script: Path
    text: str
    array: str | None = None
    units: tuple[int, ...] | None = None
    after: Role | None = None


@dataclass(frozen=True)
class SubmitPlan:
    """What a submission does, and why (one line)."""

    jobs: tuple[JobPlan, ...]
    summary: str
    units: tuple[UnitStatus, ...] = field(default_factory=tuple)


def _images_for(ws: Workspace, spec: StageSpec, options: SlurmOptions) -> Path | str | None:
    """The ``--images`` of a stage that reads the input images: the option, else the last run's."""
    from merg3r_flow.staleness import last_overrides

    if IMAGES_FIELD not in spec.params.model_fields:
        return None
    if options.images is not None:
        return options.images
    return last_overrides(ws, spec).get(IMAGES_FIELD)


def _stage_options(ws: Workspace, spec: StageSpec, options: SlurmOptions) -> list[str]:
    images = _images_for(ws, spec, options)
    return ["--images", str(images)] if images is not None else []


def _check_workspace(ws: Workspace, options: SlurmOptions) -> None:
    if ws.root.exists() and not ws.root.is_dir():
        raise InputError(f"{ws.root} is a file, not a workspace directory; choose another path")
    if not ws.root.exists() and options.images is None:
        raise InputError(
            f"{ws.root}: no such workspace; pass --images DIR to start a new one there"
        )


def _stale_front(
    ws: Workspace, pipeline: Pipeline, split: PipelineSplit, options: SlurmOptions
) -> tuple[str, str] | None:
    """(stage, reason) of the first front stage that is not fresh; None when all are."""
    from merg3r_flow.staleness import pipeline_status

    if not ws.root.is_dir():
        return (split.front[0].name, "new workspace") if split.front else None
    states = {s.stage: s for s in pipeline_status(ws, pipeline, upto=split.fanned.name)}
    for spec in split.front:
        state = states[spec.name]
        if state.state != "fresh":
            return spec.name, f"{state.state}: {state.reason}"
        if IMAGES_FIELD in spec.params.model_fields and options.images is not None:
            assert state.manifest is not None
            if state.manifest.params.get(IMAGES_FIELD) != str(options.images):
                return spec.name, f"--images {options.images} differs from its last run"
    return None


def _check_params(
    ws: Workspace, pipeline: Pipeline, options: SlurmOptions, will_run: set[str]
) -> None:
    """Resolve every stage's parameters now (a bad configuration fails here, not in a job);
    stages about to run also check their user inputs (e.g. the image folder exists)."""
    from merg3r_flow.config import check_sections
    from merg3r_flow.params import resolve_stage_params
    from merg3r_flow.staleness import external_inputs

    path = ws.config_path() if ws.root.is_dir() else None
    if path is not None:
        check_sections(ws.read_config(), pipeline.names, str(path))
    for spec in pipeline.stages:
        images = _images_for(ws, spec, options)
        overrides = {IMAGES_FIELD: images} if images is not None else None
        params = resolve_stage_params(ws, spec, overrides)
        if spec.name in will_run:
            external_inputs(spec, params)


def _values(
    split: PipelineSplit,
    stages: list[StageSpec],
    sbatch: str,
    commands: list[str],
    array: str = "",
    submit_options: str = "",
) -> dict[str, str]:
    return {
        "stages": ", ".join(s.name for s in stages),
        "fanned": split.fanned.name,
        "unit_label": split.fanned.unit_label,
        "sbatch": sbatch,
        "commands": "\n".join(commands),
        "array": array,
        "submit_options": submit_options,
    }


def _gpus(options: SlurmOptions, stages: list[StageSpec]) -> int:
    return options.gpus if any(s.uses_device for s in stages) else 0


def _front_job(ws: Workspace, split: PipelineSplit, options: SlurmOptions) -> JobPlan:
    logs = slurm_dir(ws) / "logs"
    name = job_name(ws.root, "front")
    stages = list(split.front)
    header = sbatch_lines(
        options, name=name, log=logs / "%x-%j.out", workdir=ws.root, gpus=_gpus(options, stages)
    )
    commands = [stage_command(s.name, _stage_options(ws, s, options)) for s in stages]
    values = _values(split, stages, header, commands, submit_options=options.shell_argv())
    text = render_job(
        "front", options, workspace=ws.root, merg3r=options.executable(), values=values
    )
    return JobPlan("front", name, tuple(s.name for s in stages), slurm_dir(ws) / "front.sh", text)


def _array_job(
    ws: Workspace, split: PipelineSplit, options: SlurmOptions, indices: list[int]
) -> JobPlan:
    logs = slurm_dir(ws) / "logs"
    name = job_name(ws.root, split.fanned.name)
    spec = array_spec(indices, options.max_parallel)
    header = sbatch_lines(
        options,
        name=name,
        log=logs / "%x-%A_%a.out",
        workdir=ws.root,
        gpus=_gpus(options, [split.fanned]),
        array=spec,
    )
    values = _values(split, [split.fanned], header, [], array=spec)
    text = render_job(
        "array", options, workspace=ws.root, merg3r=options.executable(), values=values
    )
    return JobPlan(
        "array",
        name,
        (split.fanned.name,),
        slurm_dir(ws) / "array.sh",
        text,
        array=spec,
        units=tuple(sorted(indices)),
    )


def _tail_job(
    ws: Workspace, split: PipelineSplit, options: SlurmOptions, after: Role | None
) -> JobPlan:
    logs = slurm_dir(ws) / "logs"
    name = job_name(ws.root, "tail")
    stages = [split.fanned, *split.tail]
    header = sbatch_lines(
        options,
        name=name,
        log=logs / "%x-%j.out",
        workdir=ws.root,
        gpus=_gpus(options, list(split.tail)),
    )
    commands = [stage_command(s.name, _stage_options(ws, s, options)) for s in stages]
    values = _values(split, stages, header, commands)
    text = render_job(
        "tail", options, workspace=ws.root, merg3r=options.executable(), values=values
    )
    return JobPlan(
        "tail",
        name,
        tuple(s.name for s in stages),
        slurm_dir(ws) / "tail.sh",
        text,
        after=after,
    )


def plan_submission(
    ws: Workspace, pipeline: Pipeline, options: SlurmOptions, *, after_front: bool = False
) -> SubmitPlan:
    """The jobs that bring the workspace up to date (see the module docstring).

    ``after_front``: called from the front job, whose stages must now be fresh.
    """
    from merg3r_flow.staleness import pipeline_status

    split = split_pipeline(pipeline)
    _check_workspace(ws, options)
    options.executable()
    stale = _stale_front(ws, pipeline, split, options)
    if stale is not None:
        if after_front:
            raise StageError(
                f"after the front job, stage '{stale[0]}' is still not fresh ({stale[1]}); see "
                "the front job's log in W/slurm/logs/"
            )
        _check_params(ws, pipeline, options, {s.name for s in split.front})
        front = _front_job(ws, split, options)
        summary = (
            f"stage '{stale[0]}' is {stale[1]}: the front job runs {', '.join(front.stages)}, "
            f"then submits the {split.fanned.name} array and the tail job"
        )
        return SubmitPlan((front,), summary)

    _check_params(ws, pipeline, options, set())
    units = unit_statuses(ws, split.fanned, read_jobs(ws))
    todo = [u.index for u in units if u.state != "done"]
    states = {s.stage: s for s in pipeline_status(ws, pipeline)}
    label = split.fanned.unit_label
    not_fresh = [s.name for s in (split.fanned, *split.tail) if states[s.name].state != "fresh"]
    jobs: list[JobPlan] = []
    if todo:
        jobs.append(_array_job(ws, split, options, todo))
    if todo or not_fresh:
        jobs.append(_tail_job(ws, split, options, "array" if todo else None))
    if not jobs:
        summary = f"every stage is fresh and all {len(units)} {label}s are done: nothing to submit"
    else:
        failed = sum(u.state == "failed" for u in units)
        which = f"{len(todo)} of {len(units)} {label}s to compute"
        which += f" ({failed} failed before)" if failed else ""
        summary = f"{which}; stages not fresh: {', '.join(not_fresh) or 'none'}"
    return SubmitPlan(tuple(jobs), summary, tuple(units))


# --------------------------------------------------------------------------- submission


def run_sbatch(argv: list[str]) -> str:
    """Run sbatch (``--parsable``) and return the job id; SlurmError with sbatch's message."""
    try:
        proc = subprocess.run(
            argv, capture_output=True, text=True, timeout=120, check=False, env=slurm_env()
        )
    except subprocess.TimeoutExpired:
        raise SlurmError(f"`{shlex.join(argv)}` did not answer within 120 s") from None
    if proc.returncode != 0:
        message = " ".join((proc.stderr or proc.stdout).split()) or f"exit code {proc.returncode}"
        raise SlurmError(
            f"sbatch refused {argv[-1]}: {message}; check --partition, --time, --mem, --gpus "
            "and --extra-sbatch"
        )
    job_id = proc.stdout.strip().split(";")[0]
    if not job_id:
        raise SlurmError(f"sbatch printed no job id for {argv[-1]}")
    return job_id


def require_sbatch() -> None:
    if shutil.which("sbatch") is None:
        raise InputError(
            "sbatch not found on PATH: run `merg3r slurm submit` where SLURM's commands are "
            "installed (a login node, or after `module load slurm`), or add --dry-run"
        )


def refuse_if_active(ws: Workspace) -> None:
    """SlurmError when a recorded job of this workspace is still queued or running."""
    records = read_jobs(ws)[-50:]
    states = scheduler_states([r.job_id for r in records])
    if not states:
        return
    active = [r.job_id for r in records if is_active(r, states)]
    if active:
        raise SlurmError(
            f"jobs {', '.join(active)} of an earlier submission for {ws.root} are still queued "
            f"or running: wait for them (`merg3r slurm status {ws.root}`) or cancel them "
            f"(`scancel {' '.join(active)}`)"
        )


def _write_script(path: Path, text: str) -> None:
    from merg3r_flow.store import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(text)
        tmp.chmod(0o755)


def submit_plan(
    ws: Workspace,
    plan: SubmitPlan,
    *,
    dry_run: bool = False,
    sbatch: Callable[[list[str]], str] = run_sbatch,
    echo: Echo = print,
) -> list[JobRecord]:
    """Write the plan's scripts to ``W/slurm/`` and submit them in order (each job recorded in
    ``jobs.json`` as soon as sbatch accepts it). ``dry_run`` prints the sbatch commands only."""
    if not plan.jobs:
        return []
    (slurm_dir(ws) / "logs").mkdir(parents=True, exist_ok=True)
    for job in plan.jobs:
        _write_script(job.script, job.text)
    ids: dict[str, str] = {}
    records: list[JobRecord] = []
    parent = os.environ.get("SLURM_JOB_ID")
    for job in plan.jobs:
        dependency = f"afterok:{ids[job.after]}" if job.after else None
        argv = ["sbatch", "--parsable"]
        if dependency:
            argv.append(f"--dependency={dependency}")
        argv.append(str(job.script))
        if dry_run:
            ids[job.role] = f"<{job.role} job id>"
            echo(f"  {job.role}: {' '.join(argv)}")
            continue
        job_id = sbatch(argv)
        ids[job.role] = job_id
        record = JobRecord(
            role=job.role,
            job_id=job_id,
            name=job.name,
            script=str(job.script.relative_to(ws.root)),
            stages=list(job.stages),
            array=job.array,
            units=list(job.units) if job.units is not None else None,
            dependency=dependency,
            parent=parent,
            submitted_at=datetime.now(UTC),
        )
        append_job(ws, record)
        records.append(record)
        echo(f"  {job.role}: {' '.join(argv)} -> job {job_id}")
    return records


def submit(
    ws: Workspace,
    pipeline: Pipeline,
    options: SlurmOptions,
    *,
    dry_run: bool = False,
    after_front: bool = False,
    sbatch: Callable[[list[str]], str] = run_sbatch,
    echo: Echo = print,
) -> tuple[SubmitPlan, list[JobRecord]]:
    """Plan and submit (the ``merg3r slurm submit`` command); returns the plan and the records."""
    if not dry_run and sbatch is run_sbatch:
        require_sbatch()
    plan = plan_submission(ws, pipeline, options, after_front=after_front)
    echo(f"slurm: {plan.summary}")
    if plan.jobs and not dry_run and not after_front:
        refuse_if_active(ws)
    records = submit_plan(ws, plan, dry_run=dry_run, sbatch=sbatch, echo=echo)
    if dry_run and plan.jobs:
        echo(f"dry run: scripts written to {slurm_dir(ws)}, nothing submitted")
    return plan, records
