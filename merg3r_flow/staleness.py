"""Is a stage fresh, stale (and why), or missing?

A stage is fresh when its manifest exists, its parameter hash matches the current resolved
parameters, its recorded input hashes match the current upstream manifests (and user-file
fingerprints), its upstream stages are fresh, and every recorded output is still on disk with
its recorded size.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel

from merg3r_flow.config import check_sections, params_dict, rename_keys
from merg3r_flow.errors import ArtifactError, UserError
from merg3r_flow.hashing import hash_json, hash_tree
from merg3r_flow.params import resolve_stage_params
from merg3r_flow.pipeline import Pipeline, StageSpec
from merg3r_flow.schemas.manifest import Manifest, OutputRecord
from merg3r_flow.store import read_json
from merg3r_flow.workspace import Workspace

State = Literal["fresh", "stale", "missing"]


@dataclass(frozen=True)
class StageState:
    """The state of one stage and a one-line reason."""

    stage: str
    state: State
    reason: str
    manifest: Manifest | None = None
    broken: bool = False  # an output is missing, modified or damaged: unusable downstream


def tree_size(path: Path) -> int:
    """Bytes of a file, or of all files under a directory."""
    return tree_stat(path)[0]


def tree_stat(path: Path) -> tuple[int, int]:
    """(bytes, latest modification time in ns) of a file, or of all files under a directory
    (0 for an empty one). A symbolic link inside a directory counts as itself, not its target
    (as :func:`merg3r_flow.hashing.hash_tree` hashes it), so a link whose target is gone or
    changed does not make the artifact unreadable or modified."""
    if path.is_file():
        st = path.stat()
        return st.st_size, st.st_mtime_ns
    total, latest = 0, 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            st = (Path(root) / f).lstat()
            total += st.st_size
            latest = max(latest, st.st_mtime_ns)
    return total, latest


def output_modified(path: Path, record: OutputRecord, verify: bool = False) -> bool:
    """Whether the output at ``path`` differs from its manifest ``record``: another size; or,
    when ``verify`` is set or a file was written after the record (a same-size edit), another
    content hash (a copy that only touched the times hashes equal: not modified)."""
    size, mtime = tree_stat(path)
    if size != record.bytes:
        return True
    touched = record.mtime_ns is not None and mtime != record.mtime_ns
    return (verify or touched) and hash_tree(path) != record.hash


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def describe_param_change(old: dict[str, Any], new: dict[str, Any]) -> str:
    """'k: 5 -> 10, seed: 0 -> 1' for the keys whose values differ."""
    keys = sorted(set(old) | set(new))
    changed = [k for k in keys if old.get(k) != new.get(k)]
    return ", ".join(f"{k}: {_short(old.get(k))} -> {_short(new.get(k))}" for k in changed[:4]) + (
        f" (+{len(changed) - 4} more)" if len(changed) > 4 else ""
    )


def read_manifest(ws: Workspace, stage: str, unit: str | None = None) -> Manifest | None:
    """The stage's manifest, None when absent; ArtifactError when damaged."""
    path = ws.manifest_path(stage, unit)
    if not path.is_file():
        return None
    return read_json(path, Manifest)


def same_params(
    recorded_hash: str,
    recorded: Mapping[str, Any],
    current: Mapping[str, Any],
    spec: StageSpec | None = None,
) -> bool:
    """Whether a manifest's recorded parameters are ``current`` (a ``params_dict``). The one
    comparison behind stage staleness, Make stamps and fanned-out units.

    With the stage's ``spec``, a run recorded by an earlier version stays fresh where it differs
    only in names or in parameters that did not exist then: the recorded values are read under
    the new names (``StageSpec.renamed_params``) and validated by the current parameter model,
    which gives a parameter added since (for example ``partition.stride``) its default; they
    are then compared with ``current``. A parameter added since and set to another value than
    its default is a change; recorded values that the model refuses never match.
    """
    target = hash_json(dict(current))
    if recorded_hash == target or spec is None:
        return recorded_hash == target
    renamed = rename_keys(recorded, spec.renamed_params)
    try:
        read_now = params_dict(spec.params.model_validate(renamed))
    except (ValueError, TypeError, UserError):  # pydantic's ValidationError is a ValueError
        return False
    return hash_json(read_now) == target


def stage_state(
    ws: Workspace,
    spec: StageSpec,
    params: BaseModel,
    upstream_states: dict[str, StageState],
    external: dict[str, str] | None = None,
    *,
    verify: bool = False,
) -> StageState:
    """State of ``spec`` given its resolved ``params`` and the states of its upstream stages.

    Outputs are checked for existence and size; ``verify`` also rehashes their content.
    """
    try:
        manifest = read_manifest(ws, spec.name)
    except ArtifactError as exc:
        return StageState(spec.name, "stale", f"manifest is damaged: {exc}", broken=True)
    if manifest is None:
        return StageState(spec.name, "missing", "never run (no manifest)")
    current = params_dict(params)
    if not same_params(manifest.params_hash, manifest.params, current, spec):
        change = describe_param_change(rename_keys(manifest.params, spec.renamed_params), current)
        return StageState(spec.name, "stale", f"parameters changed: {change}", manifest)
    for up in spec.upstream:
        up_state = upstream_states[up]
        if up_state.manifest is None:
            return StageState(spec.name, "stale", f"upstream '{up}' has no output", manifest)
        if manifest.inputs.get(up) != up_state.manifest.output_hash:
            return StageState(
                spec.name, "stale", f"upstream '{up}' changed since this ran", manifest
            )
        if up_state.state != "fresh":
            return StageState(spec.name, "stale", f"upstream '{up}' is stale", manifest)
    for key, value in (external or {}).items():
        if manifest.inputs.get(key) != value:
            return StageState(spec.name, "stale", f"input '{key}' changed since this ran", manifest)
    stage_dir = ws.stage_dir(spec.name)
    for rel, record in manifest.outputs.items():
        path = stage_dir / rel
        if not path.exists():
            return StageState(spec.name, "stale", f"output {rel} is missing", manifest, True)
        if output_modified(path, record, verify):
            return StageState(spec.name, "stale", f"output {rel} was modified", manifest, True)
    pinned = ", ".join(f"{k}={_short(v)}" for k, v in manifest.cli_overrides.items())
    return StageState(
        spec.name,
        "fresh",
        f"up to date (last run with {pinned})" if pinned else "up to date",
        manifest,
    )


def verify_upstream(ws: Workspace, spec: StageSpec, upstream: dict[str, StageState]) -> None:
    """Rehash the outputs of ``spec``'s upstream stages before the stage reads them.

    Freshness checks compare sizes only; this catches a same-size change (a tampered or
    bit-rotted artifact) before it is used. Raises ArtifactError naming the artifact.
    """
    for up in spec.upstream:
        manifest = upstream[up].manifest
        assert manifest is not None
        for rel, record in manifest.outputs.items():
            if hash_tree(ws.stage_dir(up) / rel) != record.hash:
                raise ArtifactError(
                    f"stage '{spec.name}' cannot use {ws.stage_dir(up) / rel}: its content does "
                    f"not match the hash in the manifest of '{up}' (changed since it was "
                    f"written); rerun `merg3r {up} {ws.root} --force` with the options it was "
                    "run with"
                )


def last_device_defaults(ws: Workspace, spec: StageSpec) -> dict[str, Any] | None:
    """The device defaults the stage's last run chose (None: no readable manifest)."""
    try:
        manifest = read_manifest(ws, spec.name)
    except ArtifactError:
        return None
    return dict(manifest.device_defaults) if manifest else None


def last_overrides(ws: Workspace, spec: StageSpec) -> dict[str, Any]:
    """The command-line parameters of the stage's last run (empty when none or unreadable).

    Status and upstream checks resolve a stage's parameters as defaults < configuration file <
    these, so a stage run with ``--images X`` stays fresh until the file, a default, an input
    or an output changes; a new run with other options is compared with what it is given.
    """
    try:
        manifest = read_manifest(ws, spec.name)
    except ArtifactError:
        return {}
    return dict(manifest.cli_overrides) if manifest else {}


def external_inputs(spec: StageSpec, params: BaseModel) -> dict[str, str]:
    return dict(spec.external_inputs(params)) if spec.external_inputs else {}


def pipeline_status(
    ws: Workspace, pipeline: Pipeline, upto: str | None = None, *, verify: bool = False
) -> list[StageState]:
    """State of every stage (or of those before ``upto``).

    Parameters resolve as defaults < configuration file < the last run's command-line options.
    A stage whose parameters cannot resolve is reported with the reason, not raised.
    """
    path = ws.config_path()
    check_sections(ws.read_config(), pipeline.names, str(path) if path else "configuration")
    states: dict[str, StageState] = {}
    for spec in pipeline.stages:
        if spec.name == upto:
            break
        if not ws.manifest_path(spec.name).is_file():
            states[spec.name] = StageState(spec.name, "missing", "never run (no manifest)")
            continue
        try:
            params = resolve_stage_params(
                ws, spec, last_overrides(ws, spec), recorded=last_device_defaults(ws, spec)
            )
            external = external_inputs(spec, params)
        except UserError as exc:  # reported in the table, not fatal for the other stages
            try:
                manifest = read_manifest(ws, spec.name)
            except ArtifactError as damaged:  # the cause (its recorded options are lost)
                reason = f"manifest is damaged: {damaged}"
                states[spec.name] = StageState(spec.name, "stale", reason, broken=True)
                continue
            states[spec.name] = StageState(spec.name, "stale", f"cannot resolve: {exc}", manifest)
            continue
        states[spec.name] = stage_state(ws, spec, params, states, external, verify=verify)
    return list(states.values())
