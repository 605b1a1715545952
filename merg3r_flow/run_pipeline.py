"""Whole-pipeline runs in one process: every stale stage in order (``merg3r run``, ``demo``).

A run is a sequence of :func:`merg3r_flow.runner.run_stage` calls, so each stage keeps its own
manifest, lock and staleness: a run interrupted at any stage resumes there, and options given
to ``run`` are recorded as that stage's command-line overrides exactly as if the stage command
had been called alone.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from merg3r_flow import interrupts
from merg3r_flow.config import deep_merge, did_you_mean
from merg3r_flow.devices import device_kind
from merg3r_flow.errors import ConfigError
from merg3r_flow.linked_defaults import defaults_lines
from merg3r_flow.params import resolve_with_defaults
from merg3r_flow.pipeline import Pipeline
from merg3r_flow.workspace import Workspace

Log = Callable[[str], None]


@dataclass(frozen=True)
class StageReport:
    """One stage of a run: whether it ran (or was fresh), its time, memory and counts."""

    stage: str
    ran: bool
    reason: str
    wall_time_s: float
    peak_rss_bytes: int
    summary: dict[str, Any]
    failed: bool = False


def parse_settings(items: Iterable[str], pipeline: Pipeline) -> dict[str, dict[str, Any]]:
    """``["partition.subset_size=60", ...]`` -> ``{"partition": {"subset_size": 60}}``.

    Values are parsed as YAML scalars or flow collections (``60``, ``true``, ``[1, 2]``,
    ``{weights: /w.pt}``); keys use the configuration-file spelling (underscores; dashes are
    accepted). Unknown stages are errors here; unknown keys are rejected with the valid keys
    when the stage's parameters are resolved.
    """
    import yaml

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        head, sep, text = item.partition("=")
        stage, dot, key = head.strip().partition(".")
        if not sep or not dot or not stage or not key:
            raise ConfigError(
                f"--set {item!r}: expected STAGE.KEY=VALUE, e.g. --set partition.subset_size=60"
            )
        if stage not in pipeline.names:
            raise ConfigError(
                f"--set {item!r}: unknown stage '{stage}'{did_you_mean(stage, pipeline.names)}; "
                f"stages: {', '.join(pipeline.names)}"
            )
        try:
            value = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: value is not valid YAML ({exc})") from None
        # STAGE.KEY.SUBKEY=VALUE sets one key of a mapping parameter (backend_options, ...)
        *parents, last = [part.strip().replace("-", "_") for part in key.split(".")]
        target = out.setdefault(stage, {})
        for part in parents:
            target = target.setdefault(part, {})
            if not isinstance(target, dict):
                raise ConfigError(f"--set {item!r}: {part} is set to a value and to keys")
        target[last] = value
    return out


def merge_overrides(*layers: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per-stage overrides merged left to right (later layers win key by key)."""
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for stage, values in layer.items():
            out[stage] = deep_merge(out.get(stage, {}), values)
    return out


def run_pipeline(
    ws: Workspace,
    pipeline: Pipeline,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    upto: str | None = None,
    force: bool = False,
    device: str | None = None,
    devices: list[str] | None = None,
    log: Log = lambda _msg: None,
    on_stage: Callable[[StageReport], None] = lambda _r: None,
) -> list[StageReport]:
    """Run every stage of ``pipeline`` up to ``upto`` (default: all) that is not fresh.

    Args:
        ws: the scene workspace (created by the first stage when missing).
        pipeline: the stages, in order.
        overrides: per stage, parameter values given on the command line.
        upto: last stage to run (inclusive).
        force: rerun every stage even when fresh.
        device: torch device for the stages that run models (``uses_device``).
        devices: devices for fanned-out stages (one worker each).
        log: receives warnings and per-unit progress lines.
        on_stage: called after each stage with its report (for live printing).

    Returns:
        One report per stage that was considered, in order. A failing stage raises (the
        stages before it keep their outputs, so a rerun resumes at the failing stage).
    """
    from merg3r_flow.runner import run_stage

    overrides = overrides or {}
    unknown = sorted(set(overrides) - set(pipeline.names))
    if unknown:
        raise ConfigError(f"unknown stage(s) {', '.join(unknown)}; stages: {pipeline.names}")
    names = list(pipeline.names)
    if upto is not None:
        if upto not in names:
            raise ConfigError(
                f"--upto {upto!r}: unknown stage{did_you_mean(upto, names)}; stages: "
                f"{', '.join(names)}"
            )
        names = names[: names.index(upto) + 1]
    chosen: dict[str, dict[str, Any]] = {}
    for name in pipeline.names:  # every stage's parameters are checked before anything runs,
        spec = pipeline.get(name)  # those after --upto too (a later run would refuse them)
        _params, values = resolve_with_defaults(
            ws, spec, dict(overrides.get(name, {})), device=device, peer_overrides=overrides
        )
        if values and name in names:
            chosen[name] = values
    specs = {name: pipeline.get(name) for name in chosen}
    for line in defaults_lines(device_kind(device), chosen, specs):  # said once per run
        log(line)
    reports = []
    for name in names:
        interrupts.check()  # a Ctrl-C that the last stage's libraries swallowed stops here
        spec = pipeline.get(name)
        try:
            outcome = run_stage(
                ws,
                pipeline,
                name,
                dict(overrides.get(name, {})),
                force=force,
                device=device if spec.uses_device else None,
                log=log,
                devices=devices if spec.fanned else None,
                announce=False,
                peer_overrides=overrides,
            )
        except Exception as exc:  # the table shows where the run stopped; the error is raised
            failed = StageReport(name, False, f"failed: {exc}", 0.0, 0, {}, failed=True)
            reports.append(failed)
            on_stage(failed)
            raise
        m = outcome.manifest
        report = StageReport(
            stage=name,
            ran=outcome.ran,
            reason=outcome.reason,
            wall_time_s=m.wall_time_s if outcome.ran else 0.0,
            peak_rss_bytes=m.peak_rss_bytes if outcome.ran else 0,
            summary=dict(m.summary),
        )
        reports.append(report)
        on_stage(report)
    return reports


@dataclass(frozen=True)
class PlanRow:
    """What a run will do with one stage, decided before anything runs.

    Attributes:
        stage: the stage.
        runs: whether it will run (False: fresh, kept).
        reason: why (``parameters changed: subset_size: 60 -> 100``, ``upstream 'order' will
            rerun``, ``never run``, ``up to date``).
        replaces: it has a finished output that the run will replace.
    """

    stage: str
    runs: bool
    reason: str
    replaces: bool


def plan_run(
    ws: Workspace,
    pipeline: Pipeline,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    upto: str | None = None,
    force: bool = False,
    device: str | None = None,
) -> list[PlanRow]:
    """Which stages :func:`run_pipeline` with these arguments will run, and why.

    A stage whose upstream will rerun is planned to run too (it reruns unless that upstream
    reproduces its output exactly, which the plan cannot know).
    """
    from merg3r_flow.staleness import StageState, external_inputs, pipeline_status, stage_state

    overrides = overrides or {}
    current = {s.stage: s for s in pipeline_status(ws, pipeline)}
    names = list(pipeline.names)
    if upto is not None and upto in names:
        names = names[: names.index(upto) + 1]
    rows: list[PlanRow] = []
    reruns: set[str] = set()
    states: dict[str, StageState] = {}
    for name in names:
        spec = pipeline.get(name)
        has_output = ws.manifest_path(name).is_file()
        params, _chosen = resolve_with_defaults(
            ws, spec, dict(overrides.get(name, {})), device=device, peer_overrides=overrides
        )
        external = external_inputs(spec, params)
        state = stage_state(ws, spec, params, {**current, **states}, external)
        states[name] = state
        upstream = [u for u in spec.upstream if u in reruns]
        if force:
            row = PlanRow(name, True, "forced", has_output)
        elif state.state == "missing":
            row = PlanRow(name, True, "never run", False)
        elif state.state == "stale":
            row = PlanRow(name, True, state.reason, has_output)
        elif upstream:
            row = PlanRow(name, True, f"upstream '{upstream[0]}' will rerun", has_output)
        else:
            row = PlanRow(name, False, state.reason, False)
        if row.runs:
            reruns.add(name)
        rows.append(row)
    return rows


def plan_lines(rows: list[PlanRow]) -> list[str]:
    """The plan in a few lines: the fresh stages in one, then one per stage that will run."""
    kept = [r.stage for r in rows if not r.runs]
    lines = [f"plan: {', '.join(kept)} fresh"] if kept else []
    for r in rows:
        if r.runs:
            replaced = " (replaces its finished output)" if r.replaces else ""
            lines.append(f"plan: {r.stage} will run: {r.reason}{replaced}")
    if not any(r.runs for r in rows):
        lines.append("plan: nothing to run")
    return lines


def key_counts(summary: Mapping[str, Any], limit: int = 4) -> str:
    """The first ``limit`` scalar entries of a stage summary, ``k=v`` joined by commas."""
    items = [
        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
        for k, v in summary.items()
        if isinstance(v, int | float | str) and not isinstance(v, bool)
    ]
    return ", ".join(items[:limit])
