"""Artifact I/O: the one module that writes and reads Zarr groups, Parquet tables and JSON.

Every write is atomic: the artifact is written into a temporary sibling (``.tmp.<name>.<pid>.<n>``),
flushed to disk (fsync of every file and directory), then renamed onto its final name. A crash
never leaves partial data under the final name; the next run of the stage removes the leftovers
with ``clean_temporaries`` under the stage's lock. Every read validates the artifact against its
schema (name, version, columns or arrays, dtypes and shapes) before returning it.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import shutil
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from merg3r_flow.errors import ArtifactError
from merg3r_flow.schemas.base import (
    SCHEMA_KEY,
    VERSION_KEY,
    ArtifactSchema,
    JsonSchema,
    TableSchema,
    ZarrSchema,
    arrow_type,
)

J = TypeVar("J", bound=JsonSchema)
Z = TypeVar("Z", bound=ZarrSchema)

_TMP_PREFIX = ".tmp."
_OLD_PREFIX = ".old."
_counter = itertools.count()
_RERUN = "rerun the stage that wrote it with --force"
_TMP_RE = re.compile(r"^\.(tmp|old)\..+\.(\d+)\.\d+$")


# --------------------------------------------------------------------------- atomic primitives


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(path: Path) -> None:
    """fsync every file and directory under ``path`` (or the file itself)."""
    if path.is_file():
        _fsync_path(path)
        return
    for root, _dirs, files in os.walk(path):
        for name in files:
            _fsync_path(Path(root) / name)
        _fsync_path(Path(root))


def _sibling(final: Path, prefix: str) -> Path:
    return final.parent / f"{prefix}{final.name}.{os.getpid()}.{next(_counter)}"


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary sibling path to write a file or directory into; publish it on success.

    On normal exit the temporary is fsynced and renamed onto ``final`` (an existing directory
    is first moved aside, then removed). On an exception it is deleted and ``final`` is left as
    it was.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(final, _TMP_PREFIX)
    try:
        yield tmp
        if not tmp.exists():
            raise RuntimeError(f"atomic write of {final}: nothing was written")
        fsync_tree(tmp)
        if final.is_dir() and not final.is_symlink():
            old = _sibling(final, _OLD_PREFIX)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
        _fsync_path(final.parent)
    except BaseException:
        _remove(tmp)
        raise


def remove_path(path: Path) -> None:
    """Remove the file, link or directory ``path`` (nothing when absent) without ever leaving it
    half-deleted: it is first renamed to a temporary sibling (swept by
    :func:`clean_temporaries` if the removal is interrupted), then removed."""
    path = Path(path)
    if not (path.exists() or path.is_symlink()):
        return
    old = _sibling(path, _OLD_PREFIX)
    os.replace(path, old)
    _remove(old)


def clean_temporaries(directory: Path) -> list[Path]:
    """Remove every temporary (``.tmp.*`` / ``.old.*``) left directly in ``directory``.

    Call it only while holding the directory's lock (``lock.stage_lock``: the runner holds
    ``<stage>/.lock``, a fanned unit ``<stage>/<unit>/.lock``), since all writers of a directory
    write under its lock: any temporary found then belongs to a writer that is gone. No pid
    liveness guess is made, so a killed writer's temporary is removed even when its pid was
    reused or names a process on another cluster node (a shared file system).
    """
    removed: list[Path] = []
    if not Path(directory).is_dir():
        return removed
    for entry in Path(directory).iterdir():
        if _TMP_RE.match(entry.name):
            _remove(entry)
            removed.append(entry)
    return removed


# --------------------------------------------------------------------------- schema checks


def _check_stamp(
    path: Path, found_name: Any, found_version: Any, schema: type[ArtifactSchema]
) -> None:
    if found_name is None:
        raise ArtifactError(f"{path}: not a merg3r-flow artifact (no schema stamp); {_RERUN}")
    if found_name != schema.SCHEMA_NAME:
        raise ArtifactError(
            f"{path}: holds a '{found_name}' artifact where '{schema.SCHEMA_NAME}' was expected"
        )
    try:
        version = int(found_version)
    except (TypeError, ValueError):
        raise ArtifactError(
            f"{path}: invalid schema version {found_version!r}; rerun the stage that wrote it "
            "with --force"
        ) from None
    if version != schema.SCHEMA_VERSION:
        from merg3r_flow import __version__

        raise ArtifactError(
            f"{path}: '{found_name}' schema version {found_version} is not readable by "
            f"merg3r-flow {__version__} (it reads version {schema.SCHEMA_VERSION}); rerun the "
            "stage that wrote it with --force"
        )


def _require(path: Path) -> None:
    if not path.exists():
        raise ArtifactError(f"{path}: artifact is missing; run the stage that writes it first")


# --------------------------------------------------------------------------- JSON


def write_json(path: Path, document: JsonSchema) -> None:
    """Write a JSON artifact atomically, stamped with its schema name and version."""
    payload = {SCHEMA_KEY: document.SCHEMA_NAME, VERSION_KEY: document.SCHEMA_VERSION}
    payload.update(document.model_dump(mode="json"))
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")


def read_json(path: Path, schema: type[J]) -> J:
    """Read and validate a JSON artifact."""
    path = Path(path)
    _require(path)
    try:
        payload = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(
            f"{path}: unreadable JSON ({exc}); rerun the stage that wrote it with --force"
        ) from exc
    if not isinstance(payload, dict):
        raise ArtifactError(
            f"{path}: expected a JSON object; rerun the stage that wrote it with --force"
        )
    _check_stamp(path, payload.pop(SCHEMA_KEY, None), payload.pop(VERSION_KEY, 0), schema)
    try:
        return schema.model_validate(payload)
    except ValueError as exc:
        first = str(exc).splitlines()[1:3]
        raise ArtifactError(
            f"{path}: does not match schema '{schema.SCHEMA_NAME}': {' '.join(first)}"
        ) from exc


# --------------------------------------------------------------------------- Parquet


def _parse_arrow(name: str) -> pa.DataType:
    if name.startswith("list<") and name.endswith(">"):
        return pa.list_(_parse_arrow(name[5:-1]))
    return {"string": pa.string(), "bool": pa.bool_()}.get(name) or pa.type_for_alias(name)


def arrow_schema(schema: type[TableSchema]) -> pa.Schema:
    """The Arrow schema of a table contract, with its stamp in the metadata."""
    fields = []
    for column in schema.model_fields:
        type_name, nullable = arrow_type(schema, column)
        fields.append(pa.field(column, _parse_arrow(type_name), nullable=nullable))
    meta = {SCHEMA_KEY: schema.SCHEMA_NAME, VERSION_KEY: str(schema.SCHEMA_VERSION)}
    return pa.schema(fields, metadata=meta)


def to_table(schema: type[TableSchema], columns: Mapping[str, Any] | pa.Table) -> pa.Table:
    """Build an Arrow table of a contract from columns (lists or numpy arrays), validated."""
    target = arrow_schema(schema)
    if isinstance(columns, pa.Table):
        columns = {name: columns.column(name) for name in columns.column_names}
    given, expected = set(columns), set(target.names)
    if given != expected:
        raise ValueError(
            f"table '{schema.SCHEMA_NAME}': columns {sorted(given ^ expected)} do not match the "
            f"schema (expected {sorted(expected)})"
        )
    arrays = [arrow_array(columns[field.name], field.type) for field in target]
    table = pa.Table.from_arrays(arrays, schema=target)
    _check_nulls(schema, table, "<new table>")
    return table


# pyarrow's own conversions (``pa.array`` of a list or an array, ``Array.to_numpy``) ask its
# pandas shim first, and the shim's first question imports pandas: half a second in every
# process that writes or reads a table, for a library that none of this code uses. The column
# types of the contracts (numbers, bools, strings, lists of numbers) are built from and read
# into numpy through their buffers instead; anything else takes pyarrow's own path.

_NUMPY_DTYPES: dict[pa.DataType, np.dtype] = {
    t: np.dtype(d)
    for t, d in [
        (pa.int8(), "int8"), (pa.int16(), "int16"), (pa.int32(), "int32"), (pa.int64(), "int64"),
        (pa.uint8(), "uint8"), (pa.uint16(), "uint16"), (pa.uint32(), "uint32"),
        (pa.uint64(), "uint64"), (pa.float32(), "float32"), (pa.float64(), "float64"),
    ]
}  # fmt: skip


def _validity(valid: np.ndarray) -> tuple[pa.Buffer | None, int]:
    nulls = int(valid.size - np.count_nonzero(valid))
    return (pa.py_buffer(np.packbits(valid, bitorder="little")) if nulls else None), nulls


def _cast_exact(values: np.ndarray, dtype: np.dtype, type_: pa.DataType) -> np.ndarray:
    """``values`` as ``dtype``, refusing what ``pa.array(..., safe=True)`` refuses: a fraction,
    a non-finite value or an out-of-range value into an integer or bool column."""
    if values.dtype == dtype:
        return values
    if values.dtype.kind not in "biuf":
        raise pa.ArrowInvalid(f"cannot convert values of dtype {values.dtype} to {type_}")
    with np.errstate(invalid="ignore", over="ignore"):
        out = values.astype(dtype)
        if dtype.kind in "biu" and not np.array_equal(out.astype(values.dtype), values):
            raise pa.ArrowInvalid(f"values do not fit {type_} exactly")
    return out


def _primitive(values: Any, type_: pa.DataType) -> pa.Array | None:
    is_bool = pa.types.is_boolean(type_)
    dtype = np.dtype(bool) if is_bool else _NUMPY_DTYPES.get(type_)
    if dtype is None:
        return None
    if isinstance(values, np.ndarray) and values.dtype != object:
        if values.ndim != 1:
            return None
        data, valid = values, np.ones(values.shape[0], bool)
    else:
        seq = list(values)
        valid = np.fromiter((v is not None for v in seq), bool, len(seq))
        data = np.asarray(seq if valid.all() else [0 if v is None else v for v in seq])
        if data.ndim != 1 or data.dtype == object:
            return None
        if data.size == 0:
            data = data.astype(dtype)
    data = np.ascontiguousarray(_cast_exact(data, dtype, type_))
    validity, nulls = _validity(valid)
    buffer = pa.py_buffer(np.packbits(data, bitorder="little") if is_bool else data)
    return pa.Array.from_buffers(type_, data.shape[0], [validity, buffer], null_count=nulls)


def _strings(values: Any) -> pa.Array | None:
    seq = list(values)
    if not all(v is None or isinstance(v, str) for v in seq):
        return None
    encoded = [b"" if v is None else v.encode("utf-8") for v in seq]
    offsets = np.zeros(len(seq) + 1, np.int64)
    np.cumsum([len(e) for e in encoded], out=offsets[1:])
    if offsets[-1] >= 2**31:
        return None
    validity, nulls = _validity(np.fromiter((v is not None for v in seq), bool, len(seq)))
    buffers = [validity, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(b"".join(encoded))]
    return pa.Array.from_buffers(pa.string(), len(seq), buffers, null_count=nulls)


def _lists(values: Any, type_: pa.ListType) -> pa.Array | None:
    if isinstance(values, np.ndarray) and values.ndim == 2 and values.dtype != object:
        n, k = values.shape
        valid = np.ones(n, bool)
        offsets = np.arange(n + 1, dtype=np.int64) * k
        flat = values.reshape(-1)
    else:
        rows = list(values)
        n = len(rows)
        valid = np.fromiter((r is not None for r in rows), bool, n)
        parts = [np.asarray(r) for r in rows if r is not None]
        if any(part.ndim != 1 for part in parts):
            return None
        sizes = np.zeros(n, np.int64)
        sizes[valid] = [part.size for part in parts]
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        flat = np.concatenate(parts) if parts else np.zeros(0, np.float64)
    if offsets[-1] >= 2**31:
        return None
    child = _primitive(flat, type_.value_type)
    if child is None:
        return None
    validity, nulls = _validity(valid)
    return pa.Array.from_buffers(
        type_, n, [validity, pa.py_buffer(offsets.astype(np.int32))], null_count=nulls,
        children=[child],
    )  # fmt: skip


def arrow_array(values: Any, type_: pa.DataType) -> pa.Array | pa.ChunkedArray:
    """``values`` (a list, a numpy array, or an Arrow array) as an Arrow array of ``type_``.

    Numbers, bools, strings and lists of numbers, with ``None`` for a null, are built from
    their buffers (no pandas import); an integer or bool column refuses a value it cannot hold
    exactly, as ``pa.array`` does. Anything else goes to ``pa.array``.
    """
    if isinstance(values, pa.ChunkedArray | pa.Array):
        return values if values.type.equals(type_) else values.cast(type_)
    if pa.types.is_list(type_):
        built = _lists(values, type_)
    elif pa.types.is_string(type_):
        built = _strings(values)
    else:
        built = _primitive(values, type_)
    if built is not None:
        return built
    if isinstance(values, np.ndarray) and values.ndim > 1:
        values = list(values)
    return pa.array(values, type=type_)


def column_numpy(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """A column as numpy, as ``column.to_numpy(zero_copy_only=False)`` gives it, but numbers and
    bools without nulls straight from the buffers (no pandas import). Numbers with nulls
    become float64 with NaN; strings and lists an object array (``None`` for a null, a numpy
    array per list)."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    type_, n = arr.type, len(arr)
    dtype = _NUMPY_DTYPES.get(type_)
    if n == 0 and (dtype is not None or pa.types.is_boolean(type_)):
        return np.zeros(0, dtype if dtype is not None else bool)
    if dtype is not None or (pa.types.is_boolean(type_) and not arr.null_count):
        valid = None
        if arr.null_count:
            bits = np.frombuffer(arr.buffers()[0], np.uint8)
            valid = np.unpackbits(bits, bitorder="little", count=arr.offset + n)[arr.offset :]
            valid = valid.astype(bool)
        if dtype is not None:
            data = arr.buffers()[1]
            out = np.frombuffer(data, dtype, count=n, offset=arr.offset * dtype.itemsize)
        else:
            bits = np.frombuffer(arr.buffers()[1], np.uint8)
            out = np.unpackbits(bits, bitorder="little", count=arr.offset + n)[arr.offset :]
            out = out.astype(bool)
        if valid is None:
            return out
        out = out.astype(np.float64) if out.dtype.kind != "f" else out.copy()
        out[~valid] = np.nan
        return out
    if pa.types.is_string(type_) or pa.types.is_list(type_):
        values = arr.to_pylist()
        out = np.empty(n, object)
        is_list = pa.types.is_list(type_)
        for i, v in enumerate(values):
            out[i] = np.asarray(v) if is_list and v is not None else v
        return out
    return arr.to_numpy(zero_copy_only=False)


def _check_nulls(schema: type[TableSchema], table: pa.Table, where: str) -> None:
    for field in table.schema:
        if not field.nullable and table.column(field.name).null_count:
            raise ArtifactError(
                f"{where}: column '{field.name}' of '{schema.SCHEMA_NAME}' has nulls"
            )


def write_table(
    path: Path, schema: type[TableSchema], columns: Mapping[str, Any] | pa.Table
) -> pa.Table:
    """Write a Parquet table atomically; returns the validated Arrow table."""
    table = to_table(schema, columns)
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return table


class TableWriter:
    """Appends validated row groups to a Parquet table being written (see :func:`table_writer`)."""

    def __init__(self, writer: pq.ParquetWriter, schema: type[TableSchema]) -> None:
        self._writer = writer
        self._schema = schema
        self.rows = 0

    def write(self, columns: Mapping[str, Any] | pa.Table) -> None:
        """Append the rows of ``columns`` (all columns of the schema) as one row group."""
        table = to_table(self._schema, columns)
        if table.num_rows:
            self._writer.write_table(table)
            self.rows += table.num_rows


@contextlib.contextmanager
def table_writer(path: Path, schema: type[TableSchema]) -> Iterator[TableWriter]:
    """Stream a Parquet table to ``path`` row group by row group; published atomically when the
    block ends without an error (an exception leaves no file). Memory holds one row group."""
    with atomic_path(Path(path)) as tmp:
        writer = pq.ParquetWriter(tmp, arrow_schema(schema), compression="zstd")
        try:
            yield TableWriter(writer, schema)
        finally:
            writer.close()


def float_list(values: Any) -> list[float]:
    """``values`` (any shape) as a flat list of Python floats, row-major: a list cell of a
    table row (a 3x4 pose, a 3x3 K, a rotation)."""
    return [float(v) for v in np.asarray(values, np.float64).reshape(-1)]


def write_rows(
    path: Path, schema: type[TableSchema], rows: Sequence[Mapping[str, Any]]
) -> pa.Table:
    """Write a Parquet table from row mappings (one per row, keyed by the schema's columns)."""
    return write_table(path, schema, {k: [r[k] for r in rows] for k in schema.model_fields})


def read_table(
    path: Path, schema: type[TableSchema], columns: Sequence[str] | None = None
) -> pa.Table:
    """Read a Parquet table and check its stamp, columns, types and nulls.

    Args:
        path: the ``.parquet`` file.
        schema: the row schema it must match (all its columns, whatever ``columns`` says).
        columns: read only these columns of the schema, in this order (None: all, in the
            schema's order); the others are checked in the file's footer but not loaded.
    """
    path = Path(path)
    _require(path)
    target = arrow_schema(schema)
    if columns is not None:
        unknown = sorted(set(columns) - set(target.names))
        if unknown:
            raise ValueError(f"read_table: {unknown} are not columns of '{schema.SCHEMA_NAME}'")
    try:
        with pq.ParquetFile(path) as parquet:  # one footer read for the checks and the data
            file_schema = parquet.schema_arrow
            table = parquet.read(columns=list(columns) if columns is not None else None)
    except (OSError, pa.ArrowException) as exc:
        raise ArtifactError(
            f"{path}: unreadable Parquet ({exc}); rerun the stage that wrote it with --force"
        ) from exc
    meta = {k.decode(): v.decode() for k, v in (file_schema.metadata or {}).items()}
    _check_stamp(path, meta.get(SCHEMA_KEY), meta.get(VERSION_KEY, 0), schema)
    if set(file_schema.names) != set(target.names):
        raise ArtifactError(
            f"{path}: columns {sorted(set(file_schema.names) ^ set(target.names))} do not match "
            f"schema '{schema.SCHEMA_NAME}'; rerun the stage that wrote it with --force"
        )
    for field in target:
        if file_schema.field(field.name).type != field.type:
            raise ArtifactError(
                f"{path}: column '{field.name}' is {file_schema.field(field.name).type}, schema "
                f"'{schema.SCHEMA_NAME}' says {field.type}"
            )
    _check_nulls(schema, table, str(path))
    return table.select(list(columns) if columns is not None else target.names)


# --------------------------------------------------------------------------- Zarr


def _check_arrays(path: Path, schema: type[ZarrSchema], group: Any) -> None:
    present = set(group.array_keys())
    declared = set(schema.ARRAYS)
    unknown = present - declared
    missing = {k for k, spec in schema.ARRAYS.items() if not spec.optional} - present
    if unknown or missing:
        raise ArtifactError(
            f"{path}: arrays do not match schema '{schema.SCHEMA_NAME}' "
            f"(missing {sorted(missing)}, unknown {sorted(unknown)})"
        )
    sizes: dict[str, int] = {}
    for key in sorted(present):
        spec, array = schema.ARRAYS[key], group[key]
        if np.dtype(array.dtype) != np.dtype(spec.dtype):
            raise ArtifactError(f"{path}/{key}: dtype {array.dtype}, schema says {spec.dtype}")
        if len(array.shape) != len(spec.dims):
            raise ArtifactError(f"{path}/{key}: shape {array.shape}, schema says {spec.dims}")
        for dim, n in zip(spec.dims, array.shape, strict=True):
            if isinstance(dim, int):
                if n != dim:
                    raise ArtifactError(
                        f"{path}/{key}: shape {array.shape}, schema says {spec.dims}"
                    )
            elif sizes.setdefault(dim, n) != n:
                raise ArtifactError(
                    f"{path}/{key}: dimension {dim} is {n} here but {sizes[dim]} in another array"
                )


@contextlib.contextmanager
def zarr_writer(path: Path, schema: type[Z], attrs: Z) -> Iterator[Any]:
    """Write a Zarr group atomically: yields the group (in a temporary sibling) to fill.

    On exit the arrays are checked against ``schema.ARRAYS``, the attributes (``attrs``, with the
    schema stamp) are written, and the group is published under ``path``.
    """
    import zarr

    if not isinstance(attrs, schema):
        raise TypeError(f"attrs must be a {schema.__name__}")
    with atomic_path(Path(path)) as tmp:
        group = zarr.open_group(str(tmp), mode="w")
        yield group
        _check_arrays(Path(path), schema, group)
        group.attrs.update(
            {
                SCHEMA_KEY: schema.SCHEMA_NAME,
                VERSION_KEY: schema.SCHEMA_VERSION,
                **attrs.model_dump(mode="json"),
            }
        )


def write_zarr(
    path: Path,
    schema: type[Z],
    attrs: Z,
    arrays: Mapping[str, np.ndarray],
    chunks: Mapping[str, tuple[int, ...]] | None = None,
) -> None:
    """Write a Zarr group of in-memory arrays atomically (see ``zarr_writer`` for streaming)."""
    chunks = dict(chunks or {})
    with zarr_writer(path, schema, attrs) as group:
        for key, value in arrays.items():
            value = np.asarray(value)
            group.create_array(key, data=value, chunks=chunks.get(key, "auto"))


def open_zarr(path: Path, schema: type[Z]) -> tuple[Any, Z]:
    """Open a Zarr group read-only, validated; returns (group, attributes model)."""
    import zarr

    path = Path(path)
    _require(path)
    try:
        group = zarr.open_group(str(path), mode="r")
        attrs = dict(group.attrs)
    except Exception as exc:  # zarr raises a variety of errors for damaged groups
        raise ArtifactError(
            f"{path}: unreadable Zarr group ({exc}); rerun the stage that wrote it with --force"
        ) from exc
    _check_stamp(path, attrs.pop(SCHEMA_KEY, None), attrs.pop(VERSION_KEY, 0), schema)
    try:
        _check_arrays(path, schema, group)
    except ArtifactError:
        raise
    except Exception as exc:  # a damaged array's metadata (zarr.json) raises zarr's own errors
        raise ArtifactError(
            f"{path}: unreadable Zarr array ({type(exc).__name__}: {exc}); rerun the stage that "
            "wrote it with --force"
        ) from exc
    try:
        model = schema.model_validate(attrs)
    except ValueError as exc:
        raise ArtifactError(
            f"{path}: attributes do not match schema '{schema.SCHEMA_NAME}'"
        ) from exc
    return group, model
