"""Manifest assembly: what a finished run of a stage (or of one unit of it) records.

The one owner of building manifests, used by ``runner`` (whole stages) and ``fanout`` (units of
fanned-out stages and the stage manifest that collects them). Freshness, i.e. reading manifests
back and comparing them, is ``staleness``'s; locking is ``lock``'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from merg3r_flow import __version__
from merg3r_flow.artifacts import Declares, output_problems
from merg3r_flow.config import params_dict
from merg3r_flow.hashing import hash_json, hash_tree
from merg3r_flow.pipeline import StageResult
from merg3r_flow.resources import ResourceMonitor
from merg3r_flow.schemas.manifest import Manifest, OutputRecord
from merg3r_flow.staleness import tree_stat


@dataclass(frozen=True)
class RunOutcome:
    """What ``run_stage`` did: ran (with the reason), or found the stage fresh."""

    stage: str
    ran: bool
    reason: str
    manifest: Manifest


def now() -> datetime:
    """The current time, as manifests record it (timezone-aware UTC)."""
    return datetime.now(UTC)


def check_declared(spec: Declares, relpaths: list[str]) -> None:
    """Refuse to record outputs that disagree with the stage's ``StageSpec.outputs`` (an
    undeclared file, or a declared one not written): a bug of the stage, not of the input, so
    the manifest is not written and the stage stays unfinished. Stages that declare no outputs
    (test pipelines) are not checked.

    Raises:
        RuntimeError: the disagreements, one per line.
    """
    if not spec.outputs:
        return
    problems = output_problems(spec, relpaths)
    if problems:
        raise RuntimeError(
            "a stage recorded outputs that its StageSpec does not declare (a bug):\n"
            + "\n".join(problems)
        )


def hash_outputs(directory: Path, outputs: list[str], what: str) -> dict[str, OutputRecord]:
    """Content hash and size of every output (paths relative to ``directory``)."""
    records = {}
    for rel in outputs:
        target = directory / rel
        if not target.exists():
            raise RuntimeError(f"{what} reported output {rel} but did not write it")
        size, mtime = tree_stat(target)
        records[rel] = OutputRecord(hash=hash_tree(target), bytes=size, mtime_ns=mtime)
    return records


def build_manifest(
    stage: str,
    unit: str | None,
    params: BaseModel,
    overrides: dict[str, Any] | None,
    inputs: dict[str, str],
    outputs: dict[str, OutputRecord],
    started: datetime,
    monitor: ResourceMonitor,
    result: StageResult,
    device_defaults: dict[str, Any] | None = None,
) -> Manifest:
    """The manifest of one finished run of a stage (or of one unit of it)."""
    current = params_dict(params)
    given = {k for k, v in (overrides or {}).items() if v is not None}
    return Manifest(
        stage=stage,
        unit=unit,
        params=current,
        params_hash=hash_json(current),
        cli_overrides={k: current[k] for k in sorted(given) if k in current},
        inputs=inputs,
        outputs=outputs,
        output_hash=hash_json({k: v.hash for k, v in sorted(outputs.items())}),
        package_version=__version__,
        started_at=started,
        finished_at=now(),
        wall_time_s=monitor.wall_time_s,
        peak_rss_bytes=monitor.peak_rss_bytes,
        device=result.device,
        device_defaults=dict(device_defaults or {}),
        peak_gpu_bytes=monitor.peak_gpu_bytes,
        summary=result.summary,
    )


def incomplete_manifest(
    stage: str,
    params: BaseModel,
    params_hash: str,
    started: datetime,
    monitor: ResourceMonitor,
    done: int,
    of: int,
) -> Manifest:
    """The in-memory manifest returned for a fanned stage whose units are not all done yet.

    It is never written: the stage manifest is written only once every unit is fresh.
    """
    return Manifest(
        stage=stage,
        params=params_dict(params),
        params_hash=params_hash,
        inputs={},
        outputs={},
        output_hash="",
        package_version="",
        started_at=started,
        finished_at=now(),
        wall_time_s=monitor.wall_time_s,
        peak_rss_bytes=monitor.peak_rss_bytes,
        device="-",
        summary={"done": done, "of": of},
    )
