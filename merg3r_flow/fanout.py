"""Fanned-out stages: independent units (subsets) with their own manifests and staleness.

Layout of a fanned-out stage ``S``::

    W/S/<unit>/manifest.json   one per unit: parameters, the unit's input fingerprint, outputs
    W/S/<unit>/...             the unit's artifacts
    W/S/manifest.json          written once every unit is fresh; its outputs are the units'

A unit is fresh when its manifest exists, its parameter hash and input fingerprint match, and its
outputs are intact, so rerunning redoes only missing or stale units. Units run in this process
or, with several devices, in one worker process per device (each unit exactly once). Each unit
holds its own lock, so job-array tasks computing different units never interfere. A failed unit
is reported; the others still finish.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import shutil
import time
import traceback
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from merg3r_flow import interrupts
from merg3r_flow.config import params_dict
from merg3r_flow.errors import StageError, UserError
from merg3r_flow.hashing import hash_json
from merg3r_flow.lock import stage_lock
from merg3r_flow.manifests import (
    RunOutcome,
    build_manifest,
    check_declared,
    hash_outputs,
    incomplete_manifest,
    now,
)
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec, Unit
from merg3r_flow.resources import ResourceMonitor
from merg3r_flow.schemas.manifest import Manifest, OutputRecord
from merg3r_flow.staleness import (
    StageState,
    output_modified,
    read_manifest,
    same_params,
    stage_state,
    verify_upstream,
)
from merg3r_flow.store import clean_temporaries, write_json
from merg3r_flow.workspace import Workspace

Log = Callable[[str], None]

#: Seconds a unit run waits for the stage lock to record the stage's completion.
FINISH_LOCK_WAIT_S = 120.0


def unit_state(
    ws: Workspace,
    stage: str,
    unit: Unit,
    params: Mapping[str, Any],
    spec: StageSpec | None = None,
) -> str | None:
    """None when the unit is fresh, else why it is not (``params``: the stage's current
    ``params_dict``; ``spec``: the stage's, to read earlier manifests as :func:`same_params`)."""
    try:
        manifest = read_manifest(ws, stage, unit.name)
    except UserError as exc:
        return f"manifest damaged ({exc})"
    if manifest is None:
        return "never run"
    if not same_params(manifest.params_hash, manifest.params, params, spec):
        return "parameters changed"
    if manifest.inputs.get("unit") != unit.fingerprint:
        return "inputs changed"
    unit_dir = ws.stage_dir(stage, unit.name)
    for rel, record in manifest.outputs.items():
        path = unit_dir / rel
        if not path.exists() or output_modified(path, record):
            return f"output {rel} missing or modified"
    return None


def _run_one(
    ws_root: str,
    spec_run_unit: Callable[..., Any],
    stage: str,
    params: BaseModel,
    overrides: dict[str, Any] | None,
    upstream_dirs: dict[str, str],
    unit: Unit,
    device: str | None,
) -> Manifest:
    """Compute one unit under its lock and write its manifest last (also a worker entry)."""
    ws = Workspace(Path(ws_root))
    unit_dir = ws.stage_dir(stage, unit.name)
    unit_dir.mkdir(parents=True, exist_ok=True)
    with stage_lock(unit_dir / ".lock", f"stage '{stage}' {unit.name}"):
        ws.manifest_path(stage, unit.name).unlink(missing_ok=True)
        clean_temporaries(unit_dir)
        ctx = StageContext(
            workspace=ws,
            params=params,
            out_dir=unit_dir,
            inputs={k: Path(v) for k, v in upstream_dirs.items()},
            device=device,
        )
        started = now()
        with ResourceMonitor() as monitor:
            result = spec_run_unit(ctx, unit, unit_dir)
        outputs = hash_outputs(unit_dir, result.outputs, f"{stage} {unit.name}")
        manifest = build_manifest(
            stage,
            unit.name,
            params,
            overrides,
            {"unit": unit.fingerprint},
            outputs,
            started,
            monitor,
            result,
        )
        write_json(ws.manifest_path(stage, unit.name), manifest)
    return manifest


_worker_device: dict[str, str | None] = {"device": None}


def _init_worker(devices: Any, parent: int) -> None:
    from merg3r_flow.workers import exit_with_parent

    _worker_device["device"] = devices.get()
    exit_with_parent(parent)


def _run_in_worker(*args: Any) -> Manifest:
    return _run_one(*args, device=_worker_device["device"])


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, UserError):
        return " ".join(str(exc).split())
    last = traceback.format_exception_only(type(exc), exc)[-1].strip()
    return " ".join(last.split())


def run_fanned(
    ws: Workspace,
    spec: StageSpec,
    params: BaseModel,
    overrides: dict[str, Any] | None,
    upstream: dict[str, StageState],
    external: dict[str, str],
    *,
    force: bool = False,
    select: list[int] | None = None,
    devices: list[str] | None = None,
    log: Log = lambda _msg: None,
) -> RunOutcome:
    """Run the selected (default: all) stale units, then write the stage manifest if complete."""
    assert spec.units is not None and spec.run_unit is not None
    name = spec.name
    out_dir = ws.stage_dir(name)
    upstream_dirs = {up: str(ws.stage_dir(up)) for up in spec.upstream}
    ctx = StageContext(ws, params, out_dir, {k: Path(v) for k, v in upstream_dirs.items()})
    units = spec.units(ctx)
    by_index = {u.index: u for u in units}
    if select is not None:
        missing = sorted(set(select) - set(by_index))
        if missing:
            raise StageError(
                f"{spec.unit_label} {', '.join(map(str, missing))} does not exist: this workspace "
                f"has {len(units)} {spec.unit_label}s (0-{len(units) - 1})"
            )
        chosen = [by_index[i] for i in sorted(set(select))]
    else:
        chosen = units
    state = stage_state(ws, spec, params, upstream, external)
    if state.state == "fresh" and not force and select is None:
        assert state.manifest is not None
        with contextlib.suppress(OSError):  # a read-only workspace: nothing to settle
            os.utime(ws.manifest_path(name))
        return RunOutcome(name, False, "fresh", state.manifest)

    verify_upstream(ws, spec, upstream)
    recorded = params_dict(params)  # what the unit manifests record
    params_hash = hash_json(recorded)
    todo = [u for u in chosen if force or unit_state(ws, name, u, recorded, spec) is not None]
    ws.manifest_path(name).unlink(missing_ok=True)  # the set of units is changing
    failures: dict[str, str] = {}
    started = now()
    clock = {"start": time.monotonic(), "finished": 0}
    if todo:
        fresh = len(chosen) - len(todo)
        log(
            f"{name}: {len(todo)} {spec.unit_label}{'s' if len(todo) != 1 else ''} to run"
            + (f" ({fresh} fresh)" if fresh else "")
        )

    def tally() -> str:
        """``4/11 subsets, 2 m 10 s, ETA 3 m 40 s`` after one more unit finished."""
        from merg3r_flow.progress import format_duration

        clock["finished"] += 1
        done, elapsed = clock["finished"], time.monotonic() - clock["start"]
        text = f"{done}/{len(todo)} {spec.unit_label}s, {format_duration(elapsed)}"
        if done < len(todo):
            text += f", ETA {format_duration(elapsed / done * (len(todo) - done))}"
        return text

    with ResourceMonitor() as monitor:
        if devices and len(devices) > 1 and len(todo) > 1:
            ctx_mp = multiprocessing.get_context("spawn")
            # a plain queue, inherited by each worker at its start (a Manager's queue would
            # leave its server process behind when this process is killed)
            queue = ctx_mp.Queue()
            for dev in devices:
                queue.put(dev)
            with ProcessPoolExecutor(
                len(devices),
                mp_context=ctx_mp,
                initializer=_init_worker,
                initargs=(queue, os.getpid()),
            ) as pool:
                futures = {
                    pool.submit(
                        _run_in_worker,
                        str(ws.root),
                        spec.run_unit,
                        name,
                        params,
                        overrides,
                        upstream_dirs,
                        u,
                    ): u
                    for u in todo
                }
                for fut in as_completed(futures):
                    interrupts.check()
                    u = futures[fut]
                    try:
                        fut.result()
                        log(f"{name} {u.name}: done ({tally()})")
                    except Exception as exc:  # reported per unit; the others still finish
                        failures[u.name] = _one_line(exc)
                        log(f"{name} {u.name}: failed ({tally()}): {failures[u.name]}")
        else:
            device = devices[0] if devices else None
            for u in todo:
                interrupts.check()  # one swallowed inside the last unit stops here
                try:
                    _run_one(
                        str(ws.root),
                        spec.run_unit,
                        name,
                        params,
                        overrides,
                        upstream_dirs,
                        u,
                        device,
                    )
                    log(f"{name} {u.name}: done ({tally()})")
                except Exception as exc:  # reported per unit; the others still finish
                    failures[u.name] = _one_line(exc)
                    log(f"{name} {u.name}: failed ({tally()}): {failures[u.name]}")

    # every job-array task ends here, often at the same moment: wait for the others
    with stage_lock(out_dir / ".lock", f"stage '{name}'", wait_s=FINISH_LOCK_WAIT_S):
        current = {u.name for u in units}
        for entry in out_dir.iterdir() if out_dir.is_dir() else []:
            if (
                entry.is_dir()
                and entry.name.startswith(f"{spec.unit_label}_")
                and (entry.name not in current)
            ):
                shutil.rmtree(entry)  # a unit of an earlier partition
        incomplete = [u.name for u in units if unit_state(ws, name, u, recorded, spec) is not None]
        if failures:
            first = "; ".join(f"{k}: {v}" for k, v in list(failures.items())[:3])
            raise StageError(
                f"{len(failures)} of {len(todo)} {spec.unit_label}s failed ({first}); the others "
                f"are done; rerun `merg3r {name} {ws.root}` to retry only the failed ones"
            )
        if incomplete:
            manifest = incomplete_manifest(
                name,
                params,
                params_hash,
                started,
                monitor,
                done=len(units) - len(incomplete),
                of=len(units),
            )
            return RunOutcome(
                name,
                bool(todo),
                f"{len(units) - len(incomplete)} of {len(units)} {spec.unit_label}s done",
                manifest,
            )
        outputs: dict[str, OutputRecord] = {}
        summary: dict[str, Any] = {spec.unit_label + "s": len(units)}
        unit_summaries = []
        for u in units:
            m = read_manifest(ws, name, u.name)
            assert m is not None
            for rel, rec in m.outputs.items():
                outputs[f"{u.name}/{rel}"] = rec
            unit_summaries.append(m.summary)
            if spec.combine_units is None:
                for key, value in m.summary.items():
                    if isinstance(value, int | float) and not isinstance(value, bool):
                        summary[key] = summary.get(key, 0) + value
        if spec.combine_units is not None:
            summary.update(spec.combine_units(unit_summaries))
        check_declared(spec, list(outputs))
        inputs = {up: upstream[up].manifest.output_hash for up in spec.upstream}  # type: ignore[union-attr]
        inputs.update(external)
        manifest = build_manifest(
            name,
            None,
            params,
            overrides,
            inputs,
            outputs,
            started,
            monitor,
            StageResult(outputs=list(outputs), summary=summary, device=",".join(devices or ["-"])),
        )
        write_json(ws.manifest_path(name), manifest)
    return RunOutcome(name, True, f"{len(todo)} of {len(units)} {spec.unit_label}s ran", manifest)
