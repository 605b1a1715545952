"""The stage registry: what each stage is called, its parameters, what it reads, how it runs.

``default_pipeline()`` is the one explicit list of the project's stages, in run order. Tests build
their own ``Pipeline`` of test stages with the same machinery.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

from pydantic import BaseModel

from merg3r_flow.artifacts import ArtifactSpec, artifact_path, check_declarations
from merg3r_flow.devices import DeviceDefault
from merg3r_flow.linked_defaults import LinkedDefault
from merg3r_flow.workspace import Workspace

#: the params model of a stage (``StageContext[P].params``)
P = TypeVar("P", bound=BaseModel)


@dataclass
class StageContext(Generic[P]):
    """What a stage's ``run`` function receives (``StageContext[TrackParams]``: typed params).

    Attributes:
        workspace: the scene workspace.
        params: the resolved parameters (an instance of the stage's params model).
        out_dir: the directory the stage writes its artifacts into (``W/<stage>``).
        inputs: the upstream stages' directories by stage name.
        device: the requested torch device ('cpu', 'cuda:0', ...), or None for the default.
    """

    workspace: Workspace
    params: P
    out_dir: Path
    inputs: dict[str, Path]
    device: str | None = None

    def input_path(self, stage: str, name: str) -> Path:
        """Path of the upstream ``stage``'s declared artifact ``name`` (a whole-stage one)."""
        return artifact_path(self.inputs[stage], stage, name)


@dataclass
class StageResult:
    """What a stage's ``run`` function returns.

    Attributes:
        outputs: paths (relative to ``out_dir``) of every artifact it wrote.
        summary: key counts for the manifest and the CLI summary.
        device: the device actually used.
    """

    outputs: list[str]
    summary: dict[str, Any] = field(default_factory=dict)
    device: str = "cpu"


@dataclass(frozen=True)
class Unit:
    """One independently computed piece of a fanned-out stage (e.g. one subset).

    Attributes:
        index: the unit's number (``--subset K`` selects index K).
        name: its directory under the stage directory, e.g. ``subset_0003``.
        fingerprint: hash of everything the unit reads; a change makes only this unit stale.
        payload: what ``run_unit`` needs (picklable: it may travel to a worker process).
    """

    index: int
    name: str
    fingerprint: str
    payload: Any = None


@dataclass(frozen=True)
class StageSpec:
    """One stage of the pipeline.

    Attributes:
        name: the CLI and directory name ('embed', 'infer-subset', ...).
        help: one-line description (the CLI help).
        params: pydantic model of the parameters (its fields become CLI options).
        upstream: names of the stages whose outputs it reads.
        run: the engine entry point.
        external_inputs: fingerprints of user files the stage reads (e.g. the image folder),
            computed from the parameters, so that a changed input makes it stale.
        uses_device: the stage runs torch models and takes ``--device``.
        units: for a fanned-out stage, lists its units from the upstream artifacts; each unit
            then has its own manifest and staleness, and ``run_unit`` computes one of them.
        run_unit: computes one unit into the given directory (fanned-out stages only).
        unit_label: the name of the unit selector option (``--subset``).
        combine_units: for a fanned-out stage, the stage summary from its units' summaries (in
            unit order); None sums their numeric entries.
        device_defaults: parameters whose ``auto`` default is resolved by the device (see
            :mod:`merg3r_flow.devices`).
        linked_defaults: parameters whose ``auto`` default is decided by another stage's
            parameter (see :mod:`merg3r_flow.linked_defaults`).
        renamed_params: (old name, new name) of each parameter that was renamed: the
            old name still works in the configuration file, ``--set`` and as a (hidden)
            command-line option, with a one-line warning, and a run recorded under the old name
            stays fresh (see :func:`merg3r_flow.config.rename_keys`).
        outputs: every artifact the stage writes (see :mod:`merg3r_flow.artifacts`): the one
            declaration of its layout, read by inspect and by the stages and engine code that
            read its artifacts; ``StageResult.outputs`` lists the ones a run wrote.
    """

    name: str
    help: str
    params: type[BaseModel]
    upstream: tuple[str, ...]
    run: Callable[[StageContext], StageResult] | None
    external_inputs: Callable[[Any], Mapping[str, str]] | None = None
    uses_device: bool = False
    units: Callable[[StageContext], list[Unit]] | None = None
    run_unit: Callable[[StageContext, Unit, Path], StageResult] | None = None
    unit_label: str = "unit"
    combine_units: Callable[[list[Mapping[str, Any]]], dict[str, Any]] | None = None
    device_defaults: tuple[DeviceDefault, ...] = ()
    linked_defaults: tuple[LinkedDefault, ...] = ()
    renamed_params: tuple[tuple[str, str], ...] = ()
    outputs: tuple[ArtifactSpec, ...] = ()

    def __post_init__(self) -> None:
        check_declarations(self.name, self.outputs, self.units is not None)

    @property
    def fanned(self) -> bool:
        """Whether the stage runs as independent units with their own manifests."""
        return self.units is not None

    @property
    def section(self) -> str:
        """The configuration-file section of this stage (its name)."""
        return self.name


@dataclass(frozen=True)
class Pipeline:
    """An ordered set of stages, each upstream of the ones after it."""

    stages: tuple[StageSpec, ...]

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for spec in self.stages:
            if spec.name in seen:
                raise ValueError(f"stage {spec.name} is listed twice")
            if spec.device_defaults and (spec.fanned or not spec.uses_device):
                raise ValueError(
                    f"stage {spec.name}: device defaults need a whole-stage run that takes --device"
                )
            names = {s.name for s in self.stages}
            unknown = [d.stage for d in spec.linked_defaults if d.stage not in names]
            if unknown:
                raise ValueError(f"stage {spec.name}: linked default from unknown stage {unknown}")
            missing = [u for u in spec.upstream if u not in seen]
            if missing:
                raise ValueError(f"stage {spec.name}: upstream {missing} must come before it")
            seen.add(spec.name)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def get(self, name: str) -> StageSpec:
        for spec in self.stages:
            if spec.name == name:
                return spec
        raise KeyError(name)

    def downstream(self, name: str) -> list[str]:
        """Stages that depend on ``name``, directly or transitively, in run order."""
        affected = {name}
        out = []
        for spec in self.stages:
            if any(u in affected for u in spec.upstream):
                affected.add(spec.name)
                out.append(spec.name)
        return out


def default_pipeline() -> Pipeline:
    """The project's stages in run order (the one explicit registry)."""
    from merg3r_flow.stages import STAGES

    return Pipeline(STAGES)
