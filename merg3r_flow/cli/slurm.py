"""``merg3r slurm submit|status``: run a workspace on a SLURM cluster as a front job, one array
task per subset, and a dependent tail job (see ``merg3r_flow.slurm``)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from merg3r_flow.cli.console import console
from merg3r_flow.cli.workspace_arg import WorkspaceArgument, WorkspaceOption, workspace_of
from merg3r_flow.pipeline import Pipeline
from merg3r_flow.workspace import Workspace


def build_slurm_app(pipeline: Callable[[], Pipeline]) -> typer.Typer:
    """The ``slurm`` sub-application for ``pipeline``."""
    app = typer.Typer(
        help="Run a workspace on SLURM: front job, one array task per subset, dependent tail.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
        rich_markup_mode=None,
    )

    @app.command("submit")
    def submit_command(
        workspace: WorkspaceArgument = None,
        workspace_opt: WorkspaceOption = None,
        partition: Annotated[
            str | None, typer.Option(help="SLURM partition(s) of every job [cluster default]")
        ] = None,
        time_limit: Annotated[
            str | None,
            typer.Option("--time", help="time limit per job, e.g. 01:00:00 [cluster default]"),
        ] = None,
        mem: Annotated[
            str | None, typer.Option(help="memory per job, e.g. 16G [cluster default]")
        ] = None,
        cpus_per_task: Annotated[
            int | None, typer.Option(help="CPUs per job and array task [cluster default]")
        ] = None,
        gpus: Annotated[
            int,
            typer.Option(
                help="GPUs per array task (and per front/tail job whose stages run models), "
                "as --gres=gpu:N; 0 = no gres"
            ),
        ] = 0,
        max_parallel: Annotated[
            int | None, typer.Option(help="most array tasks running at once (--array=...%N)")
        ] = None,
        images: Annotated[
            Path | None,
            typer.Option(help="input images (folder or video) for embed [its last run's]"),
        ] = None,
        merg3r: Annotated[
            Path | None,
            typer.Option(help="the merg3r executable the jobs run [the one of this install]"),
        ] = None,
        extra_sbatch: Annotated[
            list[str] | None,
            typer.Option(help="extra #SBATCH option for every job, e.g. --extra-sbatch=--qos=x"),
        ] = None,
        templates: Annotated[
            Path | None, typer.Option(help="folder of the job-script templates [workflows/slurm]")
        ] = None,
        dry_run: Annotated[
            bool, typer.Option("--dry-run", help="write the scripts, print sbatch, submit nothing")
        ] = False,
        after_front: Annotated[
            bool, typer.Option("--after-front", hidden=True, help="called by the front job")
        ] = False,
    ) -> None:
        """Submit the stale part of the pipeline: only failed or stale subsets are computed."""
        from merg3r_flow.slurm.options import make_options
        from merg3r_flow.slurm.submit import submit

        workspace = workspace_of("slurm submit", workspace, workspace_opt)

        options = make_options(
            partition=partition,
            time=time_limit,
            mem=mem,
            cpus_per_task=cpus_per_task,
            gpus=gpus,
            max_parallel=max_parallel,
            images=images,
            merg3r=merg3r,
            extra_sbatch=extra_sbatch or None,
            templates=templates,
        )
        submit(
            Workspace(workspace),
            pipeline(),
            options,
            dry_run=dry_run,
            after_front=after_front,
            echo=lambda line: console.print(line, markup=False, highlight=False),
        )

    @app.command("status")
    def status_command(
        workspace: WorkspaceArgument = None,
        workspace_opt: WorkspaceOption = None,
        as_json: Annotated[bool, typer.Option("--json", help="print JSON for scripts")] = False,
    ) -> None:
        """Recorded jobs with their SLURM state, each stage fresh/stale, each subset's state."""
        from merg3r_flow.errors import InputError

        workspace = workspace_of("slurm status", workspace, workspace_opt)

        ws = Workspace(workspace)
        if not ws.root.is_dir():
            raise InputError(f"{workspace}: no such workspace directory")
        report = slurm_report(ws, pipeline())
        if as_json:
            typer.echo(json.dumps(report, indent=2))
        else:
            _print_report(report)

    return app


def slurm_report(ws: Workspace, pipeline: Pipeline) -> dict[str, Any]:
    """Jobs, stage states and unit states of a workspace, as plain data (``status --json``)."""
    from merg3r_flow.errors import UserError
    from merg3r_flow.slurm.state import job_state, read_jobs, scheduler_states, unit_statuses
    from merg3r_flow.slurm.submit import split_pipeline
    from merg3r_flow.staleness import pipeline_status

    split = split_pipeline(pipeline)
    records = read_jobs(ws)
    states = scheduler_states([r.job_id for r in records])
    stages = [
        {"stage": s.stage, "state": s.state, "reason": s.reason}
        for s in pipeline_status(ws, pipeline)
    ]
    units: list[dict[str, Any]] = []
    units_note = ""
    front = {s["stage"]: s["state"] for s in stages}
    if all(front.get(s.name) == "fresh" for s in split.front):
        try:
            units = [
                {
                    "index": u.index,
                    "name": u.name,
                    "state": u.state,
                    "reason": u.reason,
                    "job": u.job,
                }
                for u in unit_statuses(ws, split.fanned, records, states)
            ]
        except UserError as exc:
            units_note = " ".join(str(exc).split())
    else:
        last = split.front[-1].name if split.front else "its upstream"
        units_note = f"{split.fanned.unit_label}s are known once {last} is fresh"
    jobs = [
        {
            "role": r.role,
            "job_id": r.job_id,
            "state": job_state(r, states),
            "stages": r.stages,
            "array": r.array,
            "dependency": r.dependency,
            "submitted_at": r.submitted_at.isoformat(),
        }
        for r in records
    ]
    return {
        "workspace": str(ws.root),
        "scheduler": "squeue" if states is not None else "unavailable",
        "jobs": jobs,
        "stages": stages,
        "unit_label": split.fanned.unit_label,
        "units": units,
        "units_note": units_note,
    }


def _print_report(report: dict[str, Any]) -> None:
    jobs = report["jobs"]
    if jobs:
        table = Table(title=f"SLURM jobs of {report['workspace']} (slurm/jobs.json)")
        for col in ("role", "job", "state", "stages", "array", "dependency", "submitted"):
            table.add_column(col)
        for j in jobs[-20:]:
            names = j["stages"]
            table.add_row(
                j["role"],
                j["job_id"],
                j["state"],
                names[0] if len(names) == 1 else f"{names[0]} .. {names[-1]}",
                j["array"] or "",
                j["dependency"] or "",
                j["submitted_at"][5:19].replace("T", " "),
            )
        console.print(table)
        if report["scheduler"] == "unavailable":
            console.print("job states unknown: squeue is not on PATH or cannot reach SLURM")
    else:
        console.print(f"no SLURM jobs recorded for {report['workspace']}")
    colour = {
        "fresh": "green",
        "done": "green",
        "stale": "yellow",
        "missing": "red",
        "failed": "red",
    }
    stages = Table(title="stages")
    for col in ("stage", "state", "reason"):
        stages.add_column(col)
    for s in report["stages"]:
        stages.add_row(s["stage"], f"[{colour[s['state']]}]{s['state']}[/]", s["reason"])
    console.print(stages)
    label = report["unit_label"]
    units = report["units"]
    if units:
        table = Table(title=f"{label}s")
        for col in (label, "state", "reason", "last task"):
            table.add_column(col)
        for u in units:
            table.add_row(
                str(u["index"]), f"[{colour[u['state']]}]{u['state']}[/]", u["reason"], u["job"]
            )
        console.print(table)
        done = sum(u["state"] == "done" for u in units)
        console.print(f"{done} of {len(units)} {label}s done")
    else:
        console.print(f"{label}s: {report['units_note']}")
