"""A description of each artifact on disk, for ``merg3r inspect``.

What each stage writes is its ``StageSpec.outputs`` (see :mod:`merg3r_flow.artifacts`).
:func:`describe_artifact` reads one artifact through :mod:`merg3r_flow.store` (so it is
validated against its schema) and returns its size, row count and columns (tables), arrays
with shape, dtype and value range (Zarr), content (JSON) or vertex count and bounding box
(PLY). A damaged artifact is described, not raised: ``ok`` is false and ``error`` holds the
store's message.

Value ranges are exact (Zarr arrays are scanned in blocks of bounded size); non-finite values
are counted (``nonfinite``) and left out of the range, never returned as NaN.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow import artifacts
from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.errors import UserError
from merg3r_flow.schemas.base import JsonSchema, TableSchema, ZarrSchema

#: Elements read at once when scanning a Zarr array for its range.
_BLOCK_ELEMENTS = 4_000_000
#: How an undeclared path is described: its size only.
_PLAIN_FILE = ArtifactSpec("file", "file", "file")


def spec_for(stage: str, relpath: str) -> ArtifactSpec:
    """The declared artifact matching ``relpath`` of ``stage`` (a plain ``file`` spec, only its
    kind and schema meaningful, when none matches)."""
    found = artifacts.spec_for(stage, relpath)
    return found if found is not None else _PLAIN_FILE


def stage_artifact_paths(stage_dir: Path, stage: str, recorded: list[str]) -> list[str]:
    """Relative paths of the stage's artifacts: those the manifest recorded, then any declared
    artifact present on disk that it did not record, in a stable order."""
    out = list(dict.fromkeys(recorded))
    for spec in artifacts.stage_outputs(stage):
        for path in sorted(stage_dir.glob(spec.pattern)):
            rel = path.relative_to(stage_dir).as_posix()
            if rel not in out:
                out.append(rel)
    return out


# --------------------------------------------------------------------------- numbers


def finite_or_none(value: Any) -> float | int | None:
    """A JSON-safe number: ``None`` for NaN/inf, Python ints and floats otherwise."""
    if value is None:
        return None
    if isinstance(value, bool | np.bool_):
        return int(value)
    if isinstance(value, int | np.integer):
        return int(value)
    v = float(value)
    return v if math.isfinite(v) else None


def value_range(values: np.ndarray) -> dict[str, Any]:
    """``{"min", "max", "nonfinite"}`` of a numeric or boolean array (``None`` when empty)."""
    a = np.asarray(values)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if a.size == 0 or not np.issubdtype(a.dtype, np.number):
        return {"min": None, "max": None, "nonfinite": 0}
    if np.issubdtype(a.dtype, np.floating):
        finite = np.isfinite(a)
        bad = int(a.size - np.count_nonzero(finite))
        if bad == a.size:
            return {"min": None, "max": None, "nonfinite": bad}
        a = a[finite] if bad else a
        return {"min": finite_or_none(a.min()), "max": finite_or_none(a.max()), "nonfinite": bad}
    return {"min": finite_or_none(a.min()), "max": finite_or_none(a.max()), "nonfinite": 0}


def _merge_ranges(ranges: list[dict[str, Any]]) -> dict[str, Any]:
    lows = [r["min"] for r in ranges if r["min"] is not None]
    highs = [r["max"] for r in ranges if r["max"] is not None]
    return {
        "min": min(lows) if lows else None,
        "max": max(highs) if highs else None,
        "nonfinite": sum(r["nonfinite"] for r in ranges),
    }


def zarr_array_range(array: Any) -> dict[str, Any]:
    """Exact range of a Zarr array, read in blocks along its first axis (bounded memory)."""
    shape = tuple(array.shape)
    if not shape:
        return value_range(np.asarray(array[()]))
    per_row = max(1, int(np.prod(shape[1:])))
    step = max(1, _BLOCK_ELEMENTS // per_row)
    ranges = [value_range(np.asarray(array[i : i + step])) for i in range(0, shape[0], step)]
    return _merge_ranges(ranges) if ranges else {"min": None, "max": None, "nonfinite": 0}


def tree_bytes(path: Path) -> int:
    """Bytes of a file or of every file under a directory (0 when absent)."""
    if path.is_file():
        return path.stat().st_size
    if not path.is_dir():
        return 0
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


# --------------------------------------------------------------------------- describers


def _column_info(table: Any, name: str) -> dict[str, Any]:
    import pyarrow as pa
    import pyarrow.compute as pc

    from merg3r_flow.store import column_numpy

    column = table.column(name)
    info: dict[str, Any] = {
        "name": name,
        "type": str(column.type),
        "nulls": int(column.null_count),
        "min": None,
        "max": None,
        "nonfinite": 0,
        "list_length": None,
    }
    values = column
    if pa.types.is_list(column.type):
        lengths = column_numpy(pc.list_value_length(column))
        lengths = lengths[~np.isnan(lengths.astype(float))] if lengths.size else lengths
        info["list_length"] = value_range(lengths.astype(np.int64)) if lengths.size else None
        values = pc.list_flatten(column)
    typ = values.type
    if pa.types.is_integer(typ) or pa.types.is_floating(typ) or pa.types.is_boolean(typ):
        arr = values.drop_null() if hasattr(values, "drop_null") else values
        np_values = np.asarray(column_numpy(arr))
        info.update(value_range(np_values))
    elif pa.types.is_string(typ):
        distinct = pc.count_distinct(values).as_py()
        info["distinct"] = int(distinct)
    return info


def _describe_table(path: Path, schema: type[TableSchema], out: dict[str, Any]) -> None:
    from merg3r_flow.store import read_table

    table = read_table(path, schema)
    out["rows"] = table.num_rows
    out["columns"] = [_column_info(table, name) for name in table.column_names]


def _describe_zarr(path: Path, schema: type[ZarrSchema], out: dict[str, Any]) -> None:
    from merg3r_flow.store import open_zarr

    group, attrs = open_zarr(path, schema)
    out["attrs"] = attrs.model_dump(mode="json")
    arrays = []
    for key in sorted(group.array_keys()):
        array = group[key]
        arrays.append(
            {
                "name": key,
                "dtype": str(np.dtype(array.dtype)),
                "shape": [int(n) for n in array.shape],
                "dims": [str(d) for d in schema.ARRAYS[key].dims],
                **zarr_array_range(array),
            }
        )
    out["arrays"] = arrays


def _describe_json(path: Path, schema: type[JsonSchema], out: dict[str, Any]) -> None:
    from merg3r_flow.store import read_json

    out["content"] = read_json(path, schema).model_dump(mode="json")


def _describe_ply(path: Path, out: dict[str, Any]) -> None:
    from merg3r_flow.io.ply import read_ply

    cloud = read_ply(path)
    xyz = np.asarray(cloud["xyz"])
    out["rows"] = int(xyz.shape[0])
    out["columns"] = [
        {"name": name, "type": str(np.asarray(v).dtype), "shape": list(np.asarray(v).shape)}
        | value_range(np.asarray(v))
        for name, v in sorted(cloud.items())
    ]


def _describe_colmap(path: Path, out: dict[str, Any]) -> None:
    if not path.is_dir():
        raise UserError(f"{path}: expected a COLMAP model folder; rerun export with --force")
    files = sorted(p for p in path.rglob("*") if p.is_file())
    out["content"] = {
        "files": {p.relative_to(path).as_posix(): p.stat().st_size for p in files},
    }


def describe_artifact(stage_dir: Path, stage: str, relpath: str) -> dict[str, Any]:
    """Describe ``W/<stage>/<relpath>``; never raises for a missing or damaged artifact.

    Returns a dict with the stable keys ``path, kind, schema, version, ok, error, bytes, rows,
    columns, arrays, attrs, content`` (``None`` where not applicable).
    """
    spec = spec_for(stage, relpath)
    path = stage_dir / relpath
    out: dict[str, Any] = {
        "path": relpath,
        "kind": spec.kind,
        "schema": spec.schema.SCHEMA_NAME if spec.schema else None,
        "version": spec.schema.SCHEMA_VERSION if spec.schema else None,
        "ok": True,
        "error": None,
        "bytes": tree_bytes(path),
        "rows": None,
        "columns": None,
        "arrays": None,
        "attrs": None,
        "content": None,
    }
    try:
        if not path.exists():
            raise UserError(f"{path}: artifact is missing; rerun the stage '{stage}' with --force")
        if spec.kind == "table" and spec.schema is not None:
            _describe_table(path, spec.schema, out)  # type: ignore[arg-type]
        elif spec.kind == "zarr" and spec.schema is not None:
            _describe_zarr(path, spec.schema, out)  # type: ignore[arg-type]
        elif spec.kind == "json" and spec.schema is not None:
            _describe_json(path, spec.schema, out)  # type: ignore[arg-type]
        elif spec.kind == "ply":
            _describe_ply(path, out)
        elif spec.kind == "colmap":
            _describe_colmap(path, out)
    except UserError as exc:
        out["ok"] = False
        out["error"] = " ".join(str(exc).split())
    except Exception as exc:  # a damaged chunk can fail deep inside zarr/pyarrow while scanning
        out["ok"] = False
        out["error"] = f"{path}: unreadable ({type(exc).__name__}: {' '.join(str(exc).split())})"
    return out
