"""The artifact layout: what each stage writes, declared once, on its ``StageSpec``.

Every stage lists its artifacts in ``StageSpec.outputs`` (one :class:`ArtifactSpec` each: a
short name, the path, the kind, the contract that reads it, whether it is written once per unit
of a fanned-out stage and whether it is optional). Everything else asks here for a path instead
of spelling the file name again:

- :func:`artifact_path` (``W/<stage>/<path>``, or ``<unit folder>/<path>`` of a per-unit
  artifact) and :func:`unit_dirs` (a fanned-out stage's unit folders), for the engine readers
  that are given a stage's directory (``ctx.inputs[...]``);
- ``Workspace.artifact`` / ``Workspace.unit_dirs`` and ``StageContext.input_path``, the same
  from a workspace or a stage's context;
- :func:`spec_for` and :func:`stage_outputs`, for ``merg3r inspect``.

The lookups by name go through the stage registry (``merg3r_flow.stages.STAGES``), imported
lazily, so an engine module may use them without importing the stage modules.
``tests/core/test_artifact_layout.py`` runs every stage and checks that what it writes is
exactly what it declares.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Literal, Protocol

from merg3r_flow.schemas.base import ArtifactSchema, JsonSchema, TableSchema, ZarrSchema

#: How an artifact is read: a Parquet table, a Zarr group, a JSON document (each with its
#: contract), a PLY point cloud, a COLMAP model folder, or any other file or folder (size only).
Kind = Literal["table", "zarr", "json", "ply", "colmap", "file"]

_SCHEMA_BASE: dict[str, type[ArtifactSchema]] = {
    "table": TableSchema,
    "zarr": ZarrSchema,
    "json": JsonSchema,
}
_MAGIC = set("*?[")


@dataclass(frozen=True)
class ArtifactSpec:
    """One artifact a stage writes.

    Attributes:
        name: its short name, unique within the stage (``artifact_path(d, "align", "cameras")``).
        path: where it is, relative to ``W/<stage>/``, or to the unit folder when ``unit`` is set.
        kind: how it is read (see :data:`Kind`).
        schema: the contract of a table, Zarr group or JSON document (None for the others).
        unit: for an artifact written once per unit of a fanned-out stage, the pattern of the
            unit folders (``subset_*``).
        optional: not every run writes it (a flag, the input or the backend decides).
        help: what it holds, in a few words.
    """

    name: str
    path: str
    kind: Kind
    schema: type[ArtifactSchema] | None = None
    unit: str | None = None
    optional: bool = False
    help: str = ""

    def __post_init__(self) -> None:
        parts = self.path.split("/")
        if not self.path or self.path.startswith("/") or any(p in ("", ".", "..") for p in parts):
            raise ValueError(f"artifact {self.name}: {self.path!r} is not a relative path")
        if _MAGIC & set(self.path):
            raise ValueError(f"artifact {self.name}: {self.path!r} has a wildcard")
        if self.unit is not None and ("/" in self.unit or not _MAGIC & set(self.unit)):
            raise ValueError(f"artifact {self.name}: unit {self.unit!r} is not a folder pattern")
        base = _SCHEMA_BASE.get(self.kind)
        if (self.schema is None) != (base is None) or (
            base is not None and not issubclass(self.schema, base)  # type: ignore[arg-type]
        ):
            raise ValueError(f"artifact {self.name}: kind {self.kind} with schema {self.schema}")

    @property
    def per_unit(self) -> bool:
        """Whether it is written once per unit (``W/<stage>/<unit>/<path>``)."""
        return self.unit is not None

    @property
    def pattern(self) -> str:
        """Its path relative to ``W/<stage>/``, with the unit pattern for a per-unit one."""
        return f"{self.unit}/{self.path}" if self.unit else self.path

    def at(self, directory: Path) -> Path:
        """The artifact in ``directory``: the stage's folder, or the unit's folder."""
        return Path(directory) / self.path

    def matches(self, relpath: str) -> bool:
        """Whether ``relpath`` (relative to ``W/<stage>/``) is this artifact."""
        return fnmatch.fnmatchcase(relpath, self.pattern)


def check_declarations(stage: str, outputs: Iterable[ArtifactSpec], fanned: bool) -> None:
    """Refuse a stage's declarations that name an artifact twice, mix unit patterns, or declare
    per-unit artifacts for a stage that is not fanned out (ValueError)."""
    outputs = tuple(outputs)
    names = [a.name for a in outputs]
    patterns = [a.pattern for a in outputs]
    units = {a.unit for a in outputs if a.unit is not None}
    if len(set(names)) != len(names) or len(set(patterns)) != len(patterns):
        raise ValueError(f"stage {stage}: an artifact is declared twice ({patterns})")
    if len(units) > 1 or (units and not fanned):
        raise ValueError(f"stage {stage}: per-unit artifacts {sorted(units)} need one fanned stage")


class Declares(Protocol):
    """What :func:`output_problems` reads of a ``StageSpec``."""

    name: str
    outputs: tuple[ArtifactSpec, ...]


@cache
def _layout() -> dict[str, dict[str, ArtifactSpec]]:
    from merg3r_flow.stages import STAGES  # the stage registry (a function-local edge)

    return {s.name: {a.name: a for a in s.outputs} for s in STAGES}


def stage_outputs(stage: str) -> tuple[ArtifactSpec, ...]:
    """The artifacts ``stage`` of the project's pipeline declares (none for an unknown name)."""
    return tuple(_layout().get(stage, {}).values())


def artifact_spec(stage: str, name: str) -> ArtifactSpec:
    """The artifact ``name`` of ``stage`` (KeyError naming the declared ones otherwise)."""
    declared = _layout().get(stage)
    if declared is None:
        raise KeyError(f"no stage '{stage}'")
    if name not in declared:
        raise KeyError(f"stage '{stage}' declares no artifact '{name}' (it has {list(declared)})")
    return declared[name]


def artifact_path(directory: Path, stage: str, name: str) -> Path:
    """Path of ``stage``'s artifact ``name`` in ``directory``: ``W/<stage>`` (e.g. a stage's
    ``ctx.inputs[stage]``), or the unit folder for a per-unit artifact."""
    return artifact_spec(stage, name).at(directory)


def unit_pattern(stage: str) -> str:
    """The pattern of ``stage``'s unit folders, from its per-unit artifacts (KeyError when it
    declares none)."""
    units = {a.unit for a in stage_outputs(stage) if a.unit is not None}
    if len(units) != 1:
        raise KeyError(f"stage '{stage}' declares no per-unit artifact")
    return units.pop()  # type: ignore[return-value]


def unit_dirs(stage_dir: Path, stage: str, holding: str | None = None) -> list[Path]:
    """The unit folders of the fanned-out ``stage`` under ``stage_dir``, sorted; with
    ``holding``, only those where that per-unit artifact exists."""
    stage_dir = Path(stage_dir)
    pattern = unit_pattern(stage)
    if holding is None:
        return sorted(stage_dir.glob(pattern))
    spec = artifact_spec(stage, holding)
    return sorted(p.parent for p in stage_dir.glob(f"{pattern}/{spec.path}"))


def spec_for(stage: str, relpath: str) -> ArtifactSpec | None:
    """The declared artifact of ``stage`` that ``relpath`` (relative to ``W/<stage>/``) is."""
    for spec in stage_outputs(stage):
        if spec.matches(relpath):
            return spec
    return None


def output_problems(spec: Declares, relpaths: Iterable[str]) -> list[str]:
    """How the outputs a run of ``spec`` recorded (paths relative to ``W/<stage>/``) disagree
    with its declarations: undeclared paths, and required artifacts missing (for a fanned-out
    stage: missing from a unit that recorded something). Empty when they agree."""
    relpaths = list(relpaths)
    problems = []
    for rel in relpaths:
        hits = [a.name for a in spec.outputs if a.matches(rel)]
        if len(hits) != 1:
            problems.append(f"{spec.name}: {rel} matches {len(hits)} declared artifacts {hits}")
    whole = [a for a in spec.outputs if not a.per_unit and not a.optional]
    problems += [
        f"{spec.name}: declared {a.path} was not written" for a in whole if a.path not in relpaths
    ]
    per_unit = [a for a in spec.outputs if a.per_unit]
    if per_unit:
        units = sorted({rel.split("/", 1)[0] for rel in relpaths if "/" in rel} - set(relpaths))
        units = [u for u in units if any(fnmatch.fnmatchcase(u, a.unit) for a in per_unit)]  # type: ignore[arg-type]
        for unit in units:
            problems += [
                f"{spec.name}: declared {unit}/{a.path} was not written"
                for a in per_unit
                if not a.optional and f"{unit}/{a.path}" not in relpaths
            ]
    return problems
