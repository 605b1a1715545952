"""A stage's resolved parameters: defaults < workspace configuration < overrides, then the
``auto`` device defaults resolved for the device and the linked defaults decided by other
stages' parameters (:mod:`merg3r_flow.linked_defaults`).

The one owner of parameter resolution for stages (over :func:`merg3r_flow.config.resolve_params`,
which merges and validates one model); used by ``staleness`` (status), ``runner``, ``workflow``
and the SLURM submission. It reads no manifest: what a previous run chose is passed in
(``recorded``; see :func:`merg3r_flow.staleness.last_device_defaults` and
:func:`merg3r_flow.staleness.last_overrides`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel

from merg3r_flow.config import resolve_params
from merg3r_flow.devices import resolve_device_defaults
from merg3r_flow.linked_defaults import LinkedDefault, resolve_linked_defaults
from merg3r_flow.pipeline import StageSpec
from merg3r_flow.workspace import Workspace


def resolve_stage_params(
    ws: Workspace,
    spec: StageSpec,
    overrides: dict[str, Any] | None = None,
    *,
    device: str | None = None,
    recorded: dict[str, Any] | None = None,
) -> BaseModel:
    """Resolved parameters of a stage: defaults < workspace configuration < overrides, then
    each ``auto`` device default resolved for ``device`` (see :func:`resolve_with_defaults`)."""
    return resolve_with_defaults(ws, spec, overrides, device=device, recorded=recorded)[0]


def resolve_with_defaults(
    ws: Workspace,
    spec: StageSpec,
    overrides: dict[str, Any] | None = None,
    *,
    device: str | None = None,
    recorded: dict[str, Any] | None = None,
    peer_overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> tuple[BaseModel, dict[str, Any]]:
    """(resolved parameters, the device and linked defaults chosen for them).

    ``device`` is the ``--device`` given (None: CUDA is detected); ``recorded`` are the values a
    previous run chose, re-applied instead of detecting (status, upstream checks).
    ``peer_overrides`` are the command-line options of the other stages of this run (``merg3r
    run``), which decide linked defaults (:mod:`merg3r_flow.linked_defaults`) with the
    configuration file; None (a stage command run alone, a Make stamp): the file alone.
    """
    config = ws.read_config()
    path = ws.config_path()

    def resolve(
        model: type[BaseModel],
        section: str,
        given: Mapping[str, Any] | None,
        renamed: tuple[tuple[str, str], ...] = (),
    ) -> BaseModel:
        return resolve_params(
            model,
            section,
            config.get(section),
            given,
            file_name=str(path) if path else "defaults",
            base_dir=path.parent if path else None,
            renamed=renamed,
        )

    def source(d: LinkedDefault) -> BaseModel:
        return resolve(d.params, d.stage, (peer_overrides or {}).get(d.stage))

    params = resolve(spec.params, spec.section, overrides, spec.renamed_params)
    params, chosen = resolve_device_defaults(spec.device_defaults, params, device, recorded)
    params, linked = resolve_linked_defaults(spec.linked_defaults, params, source, recorded)
    return params, {**chosen, **linked}
