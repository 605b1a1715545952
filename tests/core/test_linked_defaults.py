"""Linked defaults: one stage's ``auto`` decided by another stage's parameter, resolved once per
run, said in one line, recorded in the manifest, and staleness exact."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import pytest
from pydantic import BaseModel, ConfigDict

from merg3r_flow.linked_defaults import LinkedDefault, linked_line, resolve_linked_defaults
from merg3r_flow.pipeline import Pipeline, StageContext, StageResult, StageSpec
from merg3r_flow.run_pipeline import run_pipeline
from merg3r_flow.runner import run_stage
from merg3r_flow.staleness import pipeline_status
from merg3r_flow.workspace import Workspace


class SplitParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    layout: Literal["auto", "spread", "blocks"] = "auto"


class SolveParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    solver: Literal["network", "classic"] = "classic"


RAN: list[str] = []
LINKED = (
    LinkedDefault(
        "layout",
        "solve",
        SolveParams,
        "solver",
        lambda solver: "spread" if solver == "network" else "blocks",
        lambda layout: f"{layout} suits it",
    ),
)


def run_split(ctx: StageContext) -> StageResult:
    RAN.append(ctx.params.layout)
    assert ctx.params.layout != "auto"
    (ctx.out_dir / "split.txt").write_text(ctx.params.layout)
    return StageResult(outputs=["split.txt"])


def run_solve(ctx: StageContext) -> StageResult:
    (ctx.out_dir / "solve.txt").write_text(ctx.params.solver)
    return StageResult(outputs=["solve.txt"])


def pipe() -> Pipeline:
    return Pipeline(
        (
            StageSpec("split", "split", SplitParams, (), run_split, linked_defaults=LINKED),
            StageSpec("solve", "solve", SolveParams, ("split",), run_solve),
        )
    )


@pytest.fixture(autouse=True)
def _clear() -> None:
    RAN.clear()


def test_resolution_follows_the_deciding_value_and_keeps_explicit_values() -> None:
    params, chosen = resolve_linked_defaults(LINKED, SplitParams(), lambda d: SolveParams())
    assert params.layout == "blocks" and chosen == {"layout": "blocks"}
    network = SolveParams(solver="network")
    assert resolve_linked_defaults(LINKED, SplitParams(), lambda d: network)[0].layout == "spread"
    params, chosen = resolve_linked_defaults(LINKED, SplitParams(layout="spread"), lambda d: None)
    assert params.layout == "spread" and chosen == {}


def test_recorded_values_are_reapplied_without_asking_the_other_stage() -> None:
    def boom(_d: LinkedDefault) -> BaseModel:
        raise AssertionError("status must not resolve the deciding stage")

    params, _ = resolve_linked_defaults(LINKED, SplitParams(), boom, {"layout": "spread"})
    assert params.layout == "spread"


def test_line_names_value_source_and_reason() -> None:
    assert linked_line("split", LINKED, {"layout": "blocks"}) == (
        "split.layout=blocks (from solve.solver: blocks suits it)"
    )
    assert linked_line("split", LINKED, {"other": 1}) == ""


def test_run_decides_from_the_runs_options_records_and_reruns_on_change(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "w")
    lines: list[str] = []
    run_pipeline(ws, pipe(), log=lines.append)
    assert RAN == ["blocks"]
    assert sum(line.startswith("split.layout=blocks") for line in lines) == 1
    manifest = pipeline_status(ws, pipe())[0].manifest
    assert manifest is not None and manifest.device_defaults == {"layout": "blocks"}
    assert manifest.params["layout"] == "blocks"
    # the same options: nothing reruns
    run_pipeline(ws, pipe())
    assert RAN == ["blocks"]
    # another solver given to the run: split's resolved layout changes, so split reruns
    reports = run_pipeline(ws, pipe(), {"solve": {"solver": "network"}})
    assert RAN == ["blocks", "spread"] and reports[0].ran
    assert "layout: 'blocks' -> 'spread'" in reports[0].reason
    # status re-applies the recorded values: both fresh
    assert [s.state for s in pipeline_status(ws, pipe())] == ["fresh", "fresh"]


def test_stage_run_alone_decides_from_the_configuration_file(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "w")
    ws.root.mkdir()
    (ws.root / "merg3r.yaml").write_text("solve:\n  solver: network\n")
    assert run_stage(ws, pipe(), "split").ran and RAN == ["spread"]
    # the deciding stage's own command-line options do not carry over to a stage run alone
    run_stage(ws, pipe(), "solve", {"solver": "classic"})
    assert not run_stage(ws, pipe(), "split").ran
    (ws.root / "merg3r.yaml").write_text("solve: {}\n")
    assert run_stage(ws, pipe(), "split").ran and RAN[-1] == "blocks"


def test_linked_default_needs_a_known_stage() -> None:
    spec = StageSpec("split", "split", SplitParams, (), run_split, linked_defaults=LINKED)
    with pytest.raises(ValueError, match="linked default"):
        Pipeline((spec,))
