"""Device-aware defaults: resolved once per run, said in one line, recorded in the manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import pytest
from pydantic import BaseModel, ConfigDict

from merg3r_flow import devices
from merg3r_flow.devices import DeviceDefault, device_kind, device_line, resolve_device_defaults
from merg3r_flow.errors import ConfigError
from merg3r_flow.pipeline import Pipeline, StageContext, StageResult, StageSpec
from merg3r_flow.run_pipeline import run_pipeline
from merg3r_flow.runner import run_stage
from merg3r_flow.staleness import pipeline_status
from merg3r_flow.workspace import Workspace


class FeatParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    features: Literal["auto", "fast", "good"] = "auto"
    other: int = 1


RAN: list[str] = []
DEFAULTS = (DeviceDefault("features", cuda="good", cpu="fast", why="good is slow on a CPU"),)


def run_feat(ctx: StageContext) -> StageResult:
    RAN.append(ctx.params.features)
    assert ctx.params.features != "auto"
    (ctx.out_dir / "f.txt").write_text(ctx.params.features)
    return StageResult(outputs=["f.txt"])


def pipe() -> Pipeline:
    spec = StageSpec(
        "feat", "features", FeatParams, (), run_feat, uses_device=True, device_defaults=DEFAULTS
    )
    return Pipeline((spec,))


@pytest.fixture()
def cuda(monkeypatch: pytest.MonkeyPatch):
    """Set whether 'torch' sees CUDA: cuda(True) or cuda(False)."""
    RAN.clear()

    def set_(value: bool) -> None:
        monkeypatch.setattr(devices, "cuda_available", lambda: value)

    return set_


def test_device_kind() -> None:
    assert device_kind("cpu") == "cpu"
    assert device_kind("cuda:1") == "cuda"
    assert device_kind("cpu:0") == "cpu"
    with pytest.raises(ConfigError, match="--device 'tpu'"):
        device_kind("tpu")


@pytest.mark.parametrize(("has_cuda", "expected"), [(True, "good"), (False, "fast")])
def test_auto_resolves_by_detected_device(cuda, has_cuda: bool, expected: str) -> None:
    cuda(has_cuda)
    params, chosen = resolve_device_defaults(DEFAULTS, FeatParams(), None)
    assert params.features == expected and chosen == {"features": expected}


def test_explicit_device_wins_and_explicit_value_is_kept(cuda) -> None:
    cuda(True)
    assert resolve_device_defaults(DEFAULTS, FeatParams(), "cpu")[0].features == "fast"
    params, chosen = resolve_device_defaults(DEFAULTS, FeatParams(features="good"), "cpu")
    assert params.features == "good" and chosen == {}


def test_recorded_values_are_reapplied_without_detection(monkeypatch) -> None:
    def boom() -> bool:
        raise AssertionError("status must not detect the device")

    monkeypatch.setattr(devices, "cuda_available", boom)
    params, _ = resolve_device_defaults(DEFAULTS, FeatParams(), None, {"features": "good"})
    assert params.features == "good"


def test_line_names_the_value_the_reason_and_how_to_force() -> None:
    line = device_line("cpu", {"feat": {"features": "fast"}}, {"feat": DEFAULTS})
    assert line == (
        "no CUDA device: feat.features=fast (good is slow on a CPU); "
        "--set feat.features=good to force"
    )
    assert device_line("cuda", {"feat": {"features": "good"}}, {"feat": DEFAULTS}) == (
        "CUDA device: feat.features=good; --set feat.features=fast to force"
    )


def test_run_records_resolution_and_staleness_follows_the_device(cuda, tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "w")
    lines: list[str] = []
    cuda(False)
    outcome = run_stage(ws, pipe(), "feat", log=lines.append)
    assert outcome.ran and RAN == ["fast"]
    assert outcome.manifest.params["features"] == "fast"
    assert outcome.manifest.device_defaults == {"features": "fast"}
    assert lines and lines[0].startswith("no CUDA device: feat.features=fast")
    # the same device: fresh; an explicit value equal to the resolved one: fresh too
    assert not run_stage(ws, pipe(), "feat").ran
    assert not run_stage(ws, pipe(), "feat", {"features": "fast"}).ran
    # status re-applies the recorded value, whatever this machine has
    cuda(True)
    assert pipeline_status(ws, pipe())[0].state == "fresh"
    # a run on a CUDA machine resolves anew, so the stage reruns with the CUDA value
    outcome = run_stage(ws, pipe(), "feat")
    assert outcome.ran and "features: 'fast' -> 'good'" in outcome.reason and RAN[-1] == "good"


def test_run_pipeline_says_the_defaults_once(cuda, tmp_path: Path) -> None:
    cuda(False)
    lines: list[str] = []
    run_pipeline(Workspace(tmp_path / "w"), pipe(), log=lines.append)
    assert sum("no CUDA device" in line for line in lines) == 1


def test_device_defaults_need_a_device_stage() -> None:
    spec = StageSpec("feat", "features", FeatParams, (), run_feat, device_defaults=DEFAULTS)
    with pytest.raises(ValueError, match="device defaults"):
        Pipeline((spec,))
