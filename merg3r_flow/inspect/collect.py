"""The inspection document of a workspace: what ``merg3r inspect --json`` prints.

Shape (stable keys)::

    {"workspace": str, "package_version": str,
     "stages": [{"stage", "state", "reason", "broken",
                 "manifest": {"finished_at", "wall_time_s", "peak_rss_bytes", "peak_gpu_bytes",
                              "device", "package_version", "params", "summary"} | null,
                 "manifest_error": str | null,
                 "artifacts": [describe_artifact(...) ...],
                 "summary": {...} | null, "summary_error": str | null}],
     "eval": {...} | null, "eval_error": str | null}

A missing or stale stage is reported in ``state``/``reason``; a damaged artifact in its entry's
``ok``/``error`` and in ``summary_error``. Nothing here raises for a damaged workspace.
"""

from __future__ import annotations

import math
from typing import Any

from merg3r_flow.errors import ArtifactError, InputError, UserError
from merg3r_flow.inspect.artifacts import describe_artifact, stage_artifact_paths
from merg3r_flow.inspect.summaries import SUMMARIES, eval_summary
from merg3r_flow.pipeline import Pipeline
from merg3r_flow.workspace import Workspace


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by ``None`` (strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _manifest_dict(manifest: Any) -> dict[str, Any]:
    return {
        "finished_at": manifest.finished_at.isoformat(),
        "wall_time_s": manifest.wall_time_s,
        "peak_rss_bytes": manifest.peak_rss_bytes,
        "peak_gpu_bytes": manifest.peak_gpu_bytes,
        "device": manifest.device,
        "package_version": manifest.package_version,
        "params": manifest.params,
        "summary": manifest.summary,
    }


def inspect_stage(ws: Workspace, state: Any, *, artifacts: bool = True) -> dict[str, Any]:
    """The inspection entry of one stage, given its :class:`StageState`."""
    from merg3r_flow.staleness import read_manifest

    stage = state.stage
    entry: dict[str, Any] = {
        "stage": stage,
        "state": state.state,
        "reason": state.reason,
        "broken": state.broken,
        "manifest": None,
        "manifest_error": None,
        "artifacts": [],
        "summary": None,
        "summary_error": None,
    }
    try:
        manifest = read_manifest(ws, stage)
    except ArtifactError as exc:
        manifest = None
        entry["manifest_error"] = _one_line(exc)
    if manifest is not None:
        entry["manifest"] = _manifest_dict(manifest)
    stage_dir = ws.stage_dir(stage)
    recorded = list(manifest.outputs) if manifest is not None else []
    if artifacts and stage_dir.is_dir():
        entry["artifacts"] = [
            describe_artifact(stage_dir, stage, rel)
            for rel in stage_artifact_paths(stage_dir, stage, recorded)
        ]
    if stage in SUMMARIES and manifest is not None:
        try:
            entry["summary"] = SUMMARIES[stage](ws)
        except UserError as exc:
            entry["summary_error"] = _one_line(exc)
        except Exception as exc:  # zarr/pyarrow failing on an artifact found damaged above
            damaged = [a for a in entry["artifacts"] if not a["ok"]]
            if not damaged:
                raise
            entry["summary_error"] = (
                f"unavailable: {damaged[0]['error']} ({type(exc).__name__}: {_one_line(exc)})"
            )
    return entry


def inspect_workspace(
    ws: Workspace, pipeline: Pipeline, stage: str | None = None, *, artifacts: bool = True
) -> dict[str, Any]:
    """The inspection document of ``ws`` (every stage, or only ``stage``).

    Raises:
        InputError: the workspace folder does not exist, or ``stage`` is not a stage name.
    """
    from merg3r_flow import __version__
    from merg3r_flow.staleness import pipeline_status

    if not ws.root.is_dir():
        raise InputError(f"{ws.root}: no such workspace directory; give the scene workspace")
    if stage is not None and stage not in pipeline.names:
        raise InputError(f"unknown stage '{stage}'; choose one of {', '.join(pipeline.names)}")
    states = pipeline_status(ws, pipeline)
    chosen = [s for s in states if stage is None or s.stage == stage]
    doc: dict[str, Any] = {
        "workspace": str(ws.root),
        "package_version": __version__,
        "stages": [inspect_stage(ws, s, artifacts=artifacts) for s in chosen],
        "eval": None,
        "eval_error": None,
    }
    if stage is None:
        try:
            doc["eval"] = eval_summary(ws)
        except UserError as exc:
            doc["eval_error"] = _one_line(exc)
    return json_safe(doc)
