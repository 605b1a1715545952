"""A pipeline of three small test-only stages (a -> b -> c) on the real machinery."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.pipeline import Pipeline, StageContext, StageResult, StageSpec, Unit
from merg3r_flow.schemas.base import ArraySpec, TableSchema, ZarrSchema
from merg3r_flow.store import open_zarr, read_table, write_table, write_zarr

CALLS: list[str] = []


class ValuesGroup(ZarrSchema):
    SCHEMA_NAME: ClassVar[str] = "toy_values"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "values": ArraySpec(dtype="float32", dims=("N",)),
        "pairs": ArraySpec(dtype="int64", dims=("N", 2)),
    }
    scale: float


class SumRow(TableSchema):
    SCHEMA_NAME: ClassVar[str] = "toy_sums"
    SCHEMA_VERSION: ClassVar[int] = 1
    index: int
    value: float
    label: str


class AParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    n: int = Field(4, ge=1, description="number of values")
    scale: float = Field(1.0, description="scale of the values")
    fail: bool = Field(False, description="raise halfway (tests interrupted runs)")


class BParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    offset: float = Field(0.0, description="added to every value")
    label: str = Field("x", description="label column")


class CParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    threshold: float = Field(0.5, description="keep rows above")


def run_a(ctx: StageContext) -> StageResult:
    CALLS.append("a")
    p: AParams = ctx.params
    values = (np.arange(p.n, dtype=np.float32) * p.scale).astype(np.float32)
    if p.fail:
        raise RuntimeError("injected failure")
    write_zarr(
        ctx.out_dir / "values.zarr",
        ValuesGroup,
        ValuesGroup(scale=p.scale),
        {"values": values, "pairs": np.stack([np.arange(p.n), np.arange(p.n)], 1)},
    )
    return StageResult(outputs=["values.zarr"], summary={"n": p.n})


def run_b(ctx: StageContext) -> StageResult:
    CALLS.append("b")
    group, _attrs = open_zarr(ctx.inputs["a"] / "values.zarr", ValuesGroup)
    values = group["values"][:] + ctx.params.offset
    write_table(
        ctx.out_dir / "sums.parquet",
        SumRow,
        {
            "index": np.arange(len(values)),
            "value": values.astype(float),
            "label": [ctx.params.label] * len(values),
        },
    )
    return StageResult(outputs=["sums.parquet"], summary={"rows": len(values)})


def run_c(ctx: StageContext) -> StageResult:
    CALLS.append("c")
    table = read_table(ctx.inputs["b"] / "sums.parquet", SumRow)
    kept = [v for v in table.column("value").to_pylist() if v > ctx.params.threshold]
    (ctx.out_dir / "kept.txt").write_text(" ".join(map(str, kept)))
    return StageResult(outputs=["kept.txt"], summary={"kept": len(kept)})


def toy_pipeline() -> Pipeline:
    return Pipeline(
        (
            StageSpec("a", "make values", AParams, (), run_a),
            StageSpec("b", "offset values", BParams, ("a",), run_b),
            StageSpec("c", "threshold values", CParams, ("b",), run_c),
        )
    )


class DParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    factor: float = Field(2.0, description="multiplies each value")
    fail_unit: int = Field(-1, description="this unit raises (tests failure isolation)")


def units_d(ctx: StageContext) -> list[Unit]:
    from merg3r_flow.hashing import hash_json

    group, _attrs = open_zarr(ctx.inputs["a"] / "values.zarr", ValuesGroup)
    values = group["values"][:].tolist()
    return [Unit(i, f"part_{i:04d}", hash_json(v), payload=v) for i, v in enumerate(values)]


def run_unit_d(ctx: StageContext, unit: Unit, out: Path) -> StageResult:
    import os

    CALLS.append(f"d{unit.index}")
    marker = os.environ.get("TOY_UNIT_LOG")
    if marker:
        with open(marker, "a") as f:
            f.write(f"{unit.index} {os.getpid()} {ctx.device}\n")
    if os.environ.get("TOY_UNIT_SLEEP"):  # a long unit (tests of interrupted fan-outs)
        import time

        time.sleep(float(os.environ["TOY_UNIT_SLEEP"]))
    if unit.index == ctx.params.fail_unit:
        raise RuntimeError(f"injected failure in unit {unit.index}")
    (out / "value.txt").write_text(str(unit.payload * ctx.params.factor))
    return StageResult(outputs=["value.txt"], summary={"values": 1})


def fanned_pipeline() -> Pipeline:
    a = StageSpec("a", "make values", AParams, (), run_a)
    d = StageSpec(
        "d",
        "per-value units",
        DParams,
        ("a",),
        None,
        units=units_d,
        run_unit=run_unit_d,
        unit_label="part",
    )
    return Pipeline((a, d))
