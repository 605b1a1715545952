"""Run one stage: resolve parameters, lock, skip when fresh, run, hash outputs, write manifest."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from merg3r_flow.config import check_sections, params_dict
from merg3r_flow.devices import device_kind, require_device
from merg3r_flow.errors import StageError
from merg3r_flow.fanout import run_fanned, unit_state
from merg3r_flow.hashing import canonical_json
from merg3r_flow.linked_defaults import defaults_lines
from merg3r_flow.lock import stage_lock
from merg3r_flow.manifests import RunOutcome, build_manifest, check_declared, hash_outputs, now
from merg3r_flow.params import resolve_stage_params, resolve_with_defaults
from merg3r_flow.pipeline import Pipeline, StageContext, Unit
from merg3r_flow.resources import ResourceMonitor
from merg3r_flow.staleness import (
    external_inputs,
    pipeline_status,
    read_manifest,
    same_params,
    stage_state,
    verify_upstream,
)
from merg3r_flow.store import atomic_path, clean_temporaries, write_json
from merg3r_flow.workspace import Workspace

Log = Callable[[str], None]


def run_stage(
    ws: Workspace,
    pipeline: Pipeline,
    name: str,
    overrides: dict[str, Any] | None = None,
    *,
    force: bool = False,
    device: str | None = None,
    log: Log = lambda _msg: None,
    select: list[int] | None = None,
    devices: list[str] | None = None,
    announce: bool = True,
    peer_overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> RunOutcome:
    """Run stage ``name`` of ``pipeline`` in ``ws`` unless it is fresh (or ``force``).

    The old manifest is removed before the stage writes anything, so an interrupted run is never
    mistaken for a finished one; the new manifest is written last. Device defaults are resolved
    for ``device`` and, with ``announce``, said in one line through ``log``; linked defaults
    are decided with ``peer_overrides`` (the other stages' options of ``merg3r run``; None: the
    configuration file alone, see :func:`~merg3r_flow.params.resolve_with_defaults`).
    """
    spec = pipeline.get(name)
    if device is not None:
        require_device(device)
    if ws.root.exists() and not ws.root.is_dir():
        raise StageError(f"workspace {ws.root} is a file, not a directory; choose another path")
    path = ws.config_path()
    check_sections(ws.read_config(), pipeline.names, str(path) if path else "configuration")
    params, chosen = resolve_with_defaults(
        ws, spec, overrides, device=device, peer_overrides=peer_overrides
    )
    if chosen and announce:
        for line in defaults_lines(device_kind(device), {name: chosen}, {name: spec}):
            log(line)
    external = external_inputs(spec, params)
    upstream = {s.stage: s for s in pipeline_status(ws, pipeline, upto=name)}
    for up in spec.upstream:
        if upstream[up].broken:  # a damaged manifest too (it then has no manifest either)
            reason = upstream[up].reason
            fix = "" if "rerun" in reason else f"; rerun `merg3r {up} {ws.root}`"
            raise StageError(f"stage '{name}' cannot use the output of '{up}': {reason}{fix}")
        if upstream[up].manifest is None:
            raise StageError(
                f"stage '{name}' needs the output of '{up}': run `merg3r {up} {ws.root}` first"
            )
        if upstream[up].state != "fresh":
            log(f"warning: upstream '{up}' is stale ({upstream[up].reason}); using its last output")

    if spec.fanned:
        return run_fanned(
            ws,
            spec,
            params,
            overrides,
            upstream,
            external,
            force=force,
            select=select,
            devices=devices or ([device] if device else None),
            log=log,
        )
    out_dir = ws.stage_dir(name)
    with stage_lock(out_dir / ".lock", f"stage '{name}'"):
        state = stage_state(ws, spec, params, upstream, external)
        if state.state == "fresh" and not force:
            assert state.manifest is not None
            with contextlib.suppress(OSError):  # a read-only workspace: nothing to settle
                os.utime(ws.manifest_path(name))  # settles Make, whose targets are manifests
            return RunOutcome(name, False, "fresh", state.manifest)
        reason = "forced" if force else state.reason
        verify_upstream(ws, spec, upstream)
        ws.manifest_path(name).unlink(missing_ok=True)
        clean_temporaries(out_dir)
        started = now()
        context = StageContext(
            workspace=ws,
            params=params,
            out_dir=out_dir,
            inputs={up: ws.stage_dir(up) for up in spec.upstream},
            device=device,
        )
        assert spec.run is not None
        with ResourceMonitor() as monitor:
            result = spec.run(context)
        check_declared(spec, list(result.outputs))
        inputs = {up: upstream[up].manifest.output_hash for up in spec.upstream}  # type: ignore[union-attr]
        inputs.update(external)
        manifest = build_manifest(
            name,
            None,
            params,
            overrides,
            inputs,
            hash_outputs(out_dir, result.outputs, name),
            started,
            monitor,
            result,
            chosen,
        )
        write_json(ws.manifest_path(name), manifest)
    return RunOutcome(name, True, reason, manifest)


def write_stamp(
    ws: Workspace,
    pipeline: Pipeline,
    name: str,
    overrides: dict[str, Any] | None,
    stamp_path: os.PathLike[str] | str,
) -> bool:
    """Write the stage's parameter stamp for Make; rewrite it only when its content changes.

    The stamp holds the resolved parameters and the fingerprints of user inputs, i.e. all that
    decides freshness apart from the upstream manifests (which are Make prerequisites). Returns
    whether the file changed.
    """
    spec = pipeline.get(name)
    params = resolve_stage_params(ws, spec, overrides)
    content = canonical_json(
        {"params": params_dict(params), "inputs": external_inputs(spec, params)}
    )
    stamp = Path(stamp_path)
    manifest = read_manifest(ws, name) if ws.manifest_path(name).is_file() else None
    drifted = manifest is not None and (
        not same_params(manifest.params_hash, manifest.params, params_dict(params), spec)
        or any(manifest.inputs.get(k) != v for k, v in external_inputs(spec, params).items())
    )  # the stage was last run by hand with other parameters: make must rerun it
    if stamp.is_file() and stamp.read_text() == content and not drifted:
        return False
    with atomic_path(stamp) as tmp:
        tmp.write_text(content)
    return True


def stage_units(
    ws: Workspace, pipeline: Pipeline, name: str, overrides: dict[str, Any] | None
) -> tuple[BaseModel, list[Unit]]:
    """(resolved params, units) of the fanned stage ``name``; needs its upstream outputs."""
    spec = pipeline.get(name)
    if not spec.fanned:
        raise StageError(f"stage '{name}' has no units (only fanned-out stages do)")
    assert spec.units is not None
    params = resolve_stage_params(ws, spec, overrides)
    for up in spec.upstream:
        if not ws.manifest_path(up).is_file():
            raise StageError(
                f"stage '{name}' needs the output of '{up}': run `merg3r {up} {ws.root}` first"
            )
    inputs = {up: ws.stage_dir(up) for up in spec.upstream}
    return params, spec.units(StageContext(ws, params, ws.stage_dir(name), inputs))


def write_unit_stamp(
    ws: Workspace,
    pipeline: Pipeline,
    name: str,
    overrides: dict[str, Any] | None,
    index: int,
    stamp_path: os.PathLike[str] | str,
) -> bool:
    """Write the Make stamp of one unit of a fanned stage; rewrite it only when it changes.

    The stamp holds the resolved parameters and the unit's input fingerprint (for
    ``infer-subset``: its images' ids and content hashes), so a changed image makes exactly the
    subsets holding it stale. It is also rewritten when the unit's manifest disagrees (the unit
    was last computed with other parameters, or is missing). Returns whether the file changed.
    """
    params, units = stage_units(ws, pipeline, name, overrides)
    by_index = {u.index: u for u in units}
    if index not in by_index:
        raise StageError(
            f"{name}: unit {index} does not exist; this workspace has {len(units)} units"
        )
    unit = by_index[index]
    current = params_dict(params)
    content = canonical_json({"params": current, "unit": unit.fingerprint})
    stamp = Path(stamp_path)
    drifted = unit_state(ws, name, unit, current, pipeline.get(name)) is not None
    if stamp.is_file() and stamp.read_text() == content and not drifted:
        return False
    with atomic_path(stamp) as tmp:
        tmp.write_text(content)
    return True
