"""Parameters whose best default depends on another stage's parameter, resolved once per run.

Example: ``partition.strategy`` is ``auto`` by default and becomes the layout that the geometry
backend of ``infer-subset`` reconstructs best (interleaved subsets for a feed-forward network,
contiguous stretches of the pseudo-video for classical structure-from-motion). A stage declares
such a field in :attr:`merg3r_flow.pipeline.StageSpec.linked_defaults`.

Resolution reads the deciding stage's parameter as that stage resolves it: its defaults < the
workspace configuration file < the options given to this ``merg3r run`` (``--set
infer-subset.backend=vggt``). A stage command run alone (and a Make stamp) sees the defaults and
the configuration file only, as it does for its own parameters: for Make and SLURM runs, set
the backend in the configuration file. The value chosen is recorded in the manifest beside the
device defaults, so staleness stays exact: changing ``infer-subset.backend`` changes the
resolved ``partition.strategy``, and ``partition`` reruns; ``merg3r status`` re-applies the
recorded value.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel

from merg3r_flow.config import replace_auto


@dataclass(frozen=True)
class LinkedDefault:
    """One parameter whose ``auto`` value is decided by a parameter of another stage.

    Attributes:
        key: the field name in this stage's parameter model (its default is ``"auto"``).
        stage: the deciding stage (its configuration section).
        params: the deciding stage's parameter model.
        field: the deciding field of ``params``.
        choose: the value of ``key`` for a value of ``field``.
        why: what a chosen value means, in a few words (shown to the user).
    """

    key: str
    stage: str
    params: type[BaseModel]
    field: str
    choose: Callable[[Any], Any]
    why: Callable[[Any], str]


def resolve_linked_defaults(
    defaults: Iterable[LinkedDefault],
    params: BaseModel,
    source_params: Callable[[LinkedDefault], BaseModel],
    recorded: Mapping[str, Any] | None = None,
) -> tuple[BaseModel, dict[str, Any]]:
    """``params`` with every ``auto`` linked default replaced, and the values chosen.

    Args:
        defaults: the stage's linked fields.
        params: resolved parameters (defaults < file < command line, device defaults applied).
        source_params: the deciding stage's resolved parameters, for one linked default.
        recorded: values a previous run chose (status re-applies them instead of deciding).

    Returns:
        (parameters with no ``auto`` left in those fields, {key: chosen value}).
    """
    by_key = {d.key: d for d in defaults}

    def decide(key: str) -> Any:
        d = by_key[key]
        return d.choose(getattr(source_params(d), d.field))

    return replace_auto(params, by_key, decide, recorded)


def linked_line(stage: str, defaults: Iterable[LinkedDefault], chosen: Mapping[str, Any]) -> str:
    """The line that says what the linked ``auto`` defaults among ``chosen`` became, e.g.
    ``partition.strategy=sliding (for infer-subset.backend: ...)``; empty when none."""
    return "; ".join(
        f"{stage}.{d.key}={chosen[d.key]} (from {d.stage}.{d.field}: {d.why(chosen[d.key])})"
        for d in defaults
        if d.key in chosen
    )


def defaults_lines(
    kind: str, chosen: Mapping[str, Mapping[str, Any]], specs: Mapping[str, Any]
) -> list[str]:
    """The lines a run prints about what its ``auto`` defaults became: one for the device
    defaults of every stage (:func:`merg3r_flow.devices.device_line`), one per stage with
    linked defaults.

    Args:
        kind: the device kind (``cuda`` or ``cpu``).
        chosen: per stage, every value chosen (device and linked defaults together).
        specs: per stage, its :class:`~merg3r_flow.pipeline.StageSpec`.
    """
    from merg3r_flow.devices import device_line

    device: dict[str, dict[str, Any]] = {}
    lines: list[str] = []
    for stage, values in chosen.items():
        keys = {d.key for d in specs[stage].device_defaults}
        picked = {k: v for k, v in values.items() if k in keys}
        if picked:
            device[stage] = picked
    if device:
        defaults = {stage: specs[stage].device_defaults for stage in device}
        lines.append(device_line(kind, device, defaults))  # type: ignore[arg-type]
    for stage, values in chosen.items():
        line = linked_line(stage, specs[stage].linked_defaults, values)
        if line:
            lines.append(line)
    return lines
