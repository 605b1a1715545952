"""Every stage writes exactly the artifacts its ``StageSpec.outputs`` declares.

The declarations are the one description of the workspace layout (inspect, the stages and the
engine readers take their paths from them), so a stage that writes a file it does not declare,
or declares one it does not write, fails here.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from pathlib import Path

import pytest

from benchmarks.bench_crash import FAST  # the project's tiny, fast pipeline settings
from merg3r_flow.artifacts import (
    ArtifactSpec,
    artifact_path,
    artifact_spec,
    output_problems,
    spec_for,
    unit_dirs,
)
from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.pipeline import StageSpec, default_pipeline
from merg3r_flow.schemas.registry import artifact_schemas
from merg3r_flow.stages import STAGES
from merg3r_flow.workspace import Workspace
from tests.conftest import tiny_turntable

#: what a stage folder holds besides its artifacts
BOOKKEEPING = {"manifest.json", ".lock"}


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every stage run on the 12-frame 64x48 turntable (simulated geometry)."""
    root = tmp_path_factory.mktemp("layout")
    data = tiny_turntable(root / "data")
    w = root / "w"
    assert cli("run", data / "images", "-w", w, *FAST, "--set", "bundle-adjust.iterations=30") == 0
    return w


def _present(stage_dir: Path, spec: StageSpec) -> list[str]:
    """The paths under ``stage_dir`` that are neither bookkeeping nor hidden, relative to it:
    its entries, and for a fanned-out stage the entries of each unit folder."""
    out = []
    for entry in sorted(stage_dir.iterdir()):
        if entry.name in BOOKKEEPING or entry.name.startswith("."):
            continue
        if spec.fanned and entry.is_dir():
            out += [
                f"{entry.name}/{p.name}"
                for p in sorted(entry.iterdir())
                if p.name not in BOOKKEEPING and not p.name.startswith(".")
            ]
        else:
            out.append(entry.name)
    return out


def test_declarations_are_well_formed() -> None:
    registered = {s.SCHEMA_NAME: s for s in artifact_schemas()}
    for spec in STAGES:
        assert spec.outputs, f"{spec.name} declares no outputs"
        for a in spec.outputs:
            if a.schema is not None:
                assert registered.get(a.schema.SCHEMA_NAME) is a.schema, (spec.name, a.name)
            assert artifact_spec(spec.name, a.name) is a
            assert spec_for(spec.name, a.pattern.replace("*", "0001")) is a
        assert any(a.per_unit for a in spec.outputs) == spec.fanned, spec.name
    with pytest.raises(KeyError, match="declares no artifact 'camera'"):
        artifact_path(Path("w/align"), "align", "camera")
    with pytest.raises(ValueError, match="kind table"):
        ArtifactSpec("x", "x.parquet", "table")  # a table without its contract
    with pytest.raises(ValueError, match="wildcard"):
        ArtifactSpec("x", "subset_*/x.ply", "ply")  # a unit pattern belongs in ``unit``
    with pytest.raises(ValueError, match="declared twice"):
        dataclasses.replace(STAGES[0], outputs=STAGES[0].outputs * 2)


def test_every_stage_writes_what_it_declares(workspace: Path) -> None:
    from merg3r_flow.staleness import read_manifest

    ws = Workspace(workspace)
    for spec in default_pipeline().stages:
        manifest = read_manifest(ws, spec.name)
        assert manifest is not None, spec.name
        recorded = sorted(manifest.outputs)
        # what the run returned in StageResult.outputs (hashed into the manifest)
        assert output_problems(spec, recorded) == [], spec.name
        # what is on disk: nothing undeclared, nothing written but not recorded
        present = _present(ws.stage_dir(spec.name), spec)
        assert sorted(present) == recorded, spec.name
        for rel in recorded:
            assert (ws.stage_dir(spec.name) / rel).exists(), (spec.name, rel)


def test_the_unit_folders_are_the_units(workspace: Path) -> None:
    ws = Workspace(workspace)
    from merg3r_flow.staleness import read_manifest

    folders = ws.unit_dirs("infer-subset")
    assert folders and folders == unit_dirs(ws.stage_dir("infer-subset"), "infer-subset")
    assert ws.unit_dirs("infer-subset", holding="prediction") == folders
    assert ws.unit_dirs("infer-subset", holding="pairs") == []  # the simulated backend
    for folder in folders:
        assert read_manifest(ws, "infer-subset", folder.name) is not None
        assert ws.artifact("infer-subset", "prediction", folder.name).is_dir()
    with pytest.raises(ValueError, match="unit"):
        ws.artifact("infer-subset", "prediction")


def test_a_drifted_declaration_is_found(workspace: Path) -> None:
    """The check above can fail: a declaration that lost an artifact, renamed one, or gained
    one the stage never writes."""
    from merg3r_flow.staleness import read_manifest

    ws = Workspace(workspace)
    align = default_pipeline().get("align")
    recorded = sorted(read_manifest(ws, "align").outputs)  # type: ignore[union-attr]
    lost = dataclasses.replace(align, outputs=align.outputs[:-1])
    renamed = dataclasses.replace(
        align, outputs=(*align.outputs[:-1], dataclasses.replace(align.outputs[-1], path="c.pq"))
    )
    extra = ArtifactSpec("extra", "extra.json", "file")
    gained = dataclasses.replace(align, outputs=(*align.outputs, extra))
    assert output_problems(lost, recorded) == [
        "align: cameras.parquet matches 0 declared artifacts []"
    ]
    assert len(output_problems(renamed, recorded)) == 2
    assert output_problems(gained, recorded) == ["align: declared extra.json was not written"]
    infer = default_pipeline().get("infer-subset")
    units = sorted(read_manifest(ws, "infer-subset").outputs)  # type: ignore[union-attr]
    required = dataclasses.replace(infer.outputs[1], optional=False)
    strict = dataclasses.replace(infer, outputs=(infer.outputs[0], required, infer.outputs[2]))
    assert len(output_problems(strict, units)) == len(units)  # every unit lacks pairs.parquet


def _writes_paragraph(doc: str) -> str:
    match = re.search(r"^Writes:(.*?)(?:\n\s*\n|\Z)", doc, re.S | re.M)
    return match.group(1) if match else ""


def test_docstrings_leave_the_layout_to_the_declarations() -> None:
    """Item of issue 23: a stage module's "Writes:" paragraph points at ``SPEC.outputs``
    instead of listing the file names a third time."""
    for spec in STAGES:
        entry = spec.run or spec.run_unit
        module = importlib.import_module(entry.__module__)  # type: ignore[union-attr]
        writes = _writes_paragraph(module.__doc__ or "")
        assert "``SPEC.outputs``" in writes, spec.name
        named = set(re.findall(r"``([^`]+)``", writes)) - {"SPEC.outputs"}
        paths = {a.path for a in spec.outputs} | {a.pattern for a in spec.outputs}
        listed = {n.split("/")[-1] for n in named} & paths
        assert not listed, (spec.name, listed)
