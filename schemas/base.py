"""Base classes of the artifact contracts.

Every artifact a stage writes is described by one pydantic model:

- ``TableSchema``: a Parquet table. The model's fields are the table's columns (one row is one
  model instance); column types map to Arrow types (see ``arrow_type``).
- ``ZarrSchema``: a Zarr group. The model's fields are the group's attributes, and the class
  variable ``ARRAYS`` declares the arrays with dtype and symbolic dimensions (e.g. ``("T", 3, 4)``);
  the same symbol must have the same length in every array of the group.
- ``JsonSchema``: a JSON document (manifests, metrics): the model's fields are its keys.

Each class names itself (``SCHEMA_NAME``) and carries a ``SCHEMA_VERSION``. Writers stamp both into
the artifact (Parquet key-value metadata, Zarr attributes ``_schema``/``_schema_version``, JSON
keys ``_schema``/``_schema_version``); readers refuse an artifact of another name or version.
"""

from __future__ import annotations

import types
import typing
from typing import Any, ClassVar, Literal, Union

from pydantic import BaseModel, ConfigDict

SCHEMA_KEY = "_schema"
VERSION_KEY = "_schema_version"


class ArraySpec(BaseModel):
    """One array of a Zarr group: dtype (numpy name) and dimensions (symbols or fixed sizes)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dtype: str
    dims: tuple[str | int, ...]
    description: str = ""
    optional: bool = False


class ArtifactSchema(BaseModel):
    """Common base: a named, versioned contract. Unknown keys are rejected.

    Non-finite floats are written as the JSON constants ``NaN`` / ``Infinity`` (as Python's
    ``json`` module and Zarr's attributes read them), in typed and untyped fields alike, so a
    stage's NaN statistic reads back as NaN rather than as null.
    """

    model_config = ConfigDict(extra="forbid", ser_json_inf_nan="constants")

    SCHEMA_NAME: ClassVar[str] = ""
    SCHEMA_VERSION: ClassVar[int] = 1
    KIND: ClassVar[Literal["table", "zarr", "json"]]


class TableSchema(ArtifactSchema):
    """A Parquet table; fields are columns. ``ARROW_TYPES`` overrides a column's Arrow type."""

    KIND: ClassVar[Literal["table", "zarr", "json"]] = "table"
    ARROW_TYPES: ClassVar[dict[str, str]] = {}


class ZarrSchema(ArtifactSchema):
    """A Zarr group; fields are group attributes, ``ARRAYS`` the arrays it holds."""

    KIND: ClassVar[Literal["table", "zarr", "json"]] = "zarr"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {}


class JsonSchema(ArtifactSchema):
    """A JSON document; fields are its keys."""

    KIND: ClassVar[Literal["table", "zarr", "json"]] = "json"


_ARROW_BY_PY = {int: "int64", float: "float64", str: "string", bool: "bool"}


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def arrow_type(schema: type[TableSchema], column: str) -> tuple[str, bool]:
    """Arrow type name (``int64``, ``list<float64>``, ...) and nullability of a column."""
    field = schema.model_fields[column]
    tp, nullable = _unwrap_optional(field.annotation)
    if column in schema.ARROW_TYPES:
        return schema.ARROW_TYPES[column], nullable
    if typing.get_origin(tp) is Literal:
        return "string", nullable
    if tp in _ARROW_BY_PY:
        return _ARROW_BY_PY[tp], nullable
    if typing.get_origin(tp) in (list, tuple):
        (inner,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        return f"list<{_ARROW_BY_PY[inner]}>", nullable
    raise TypeError(f"{schema.__name__}.{column}: no Arrow type for {field.annotation!r}")


def json_schema_document(schema: type[ArtifactSchema]) -> dict[str, Any]:
    """The JSON Schema committed under ``schemas/json/`` for one artifact model."""
    doc = schema.model_json_schema()
    extra: dict[str, Any] = {
        "name": schema.SCHEMA_NAME,
        "version": schema.SCHEMA_VERSION,
        "kind": schema.KIND,
    }
    if issubclass(schema, TableSchema):
        extra["columns"] = {
            name: {
                "arrow_type": arrow_type(schema, name)[0],
                "nullable": arrow_type(schema, name)[1],
            }
            for name in schema.model_fields
        }
    if issubclass(schema, ZarrSchema):
        extra["arrays"] = {k: v.model_dump() for k, v in schema.ARRAYS.items()}
    doc["x-merg3r"] = extra
    return doc
