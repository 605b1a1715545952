"""Artifact store: round trips, atomic writes, schema refusal."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from datetime import UTC
from pathlib import Path
from typing import ClassVar

import numpy as np
import pyarrow.parquet as pq
import pytest

from merg3r_flow.errors import ArtifactError
from merg3r_flow.schemas.base import ArraySpec
from merg3r_flow.schemas.manifest import Manifest
from merg3r_flow.store import (
    atomic_path,
    clean_temporaries,
    open_zarr,
    read_json,
    read_table,
    write_json,
    write_table,
    write_zarr,
    zarr_writer,
)
from tests.core.toy import SumRow, ValuesGroup


def _values(n: int = 5) -> dict[str, np.ndarray]:
    return {
        "values": np.linspace(0, 1, n, dtype=np.float32),
        "pairs": np.arange(2 * n, dtype=np.int64).reshape(n, 2),
    }


def test_zarr_round_trip(tmp_path: Path) -> None:
    arrays = _values()
    write_zarr(
        tmp_path / "v.zarr", ValuesGroup, ValuesGroup(scale=2.5), arrays, chunks={"values": (2,)}
    )
    group, attrs = open_zarr(tmp_path / "v.zarr", ValuesGroup)
    assert attrs.scale == 2.5
    np.testing.assert_array_equal(group["values"][:], arrays["values"])
    np.testing.assert_array_equal(group["pairs"][:], arrays["pairs"])
    assert group["values"].chunks == (2,)


def test_parquet_round_trip(tmp_path: Path) -> None:
    write_table(
        tmp_path / "t.parquet",
        SumRow,
        {"index": [0, 1], "value": np.array([0.5, 1.5]), "label": ["a", "b"]},
    )
    table = read_table(tmp_path / "t.parquet", SumRow)
    assert table.column("label").to_pylist() == ["a", "b"]
    assert str(table.schema.field("index").type) == "int64"


def test_json_round_trip_and_stamp(tmp_path: Path) -> None:
    from datetime import datetime

    now = datetime.now(UTC)
    m = Manifest(
        stage="x",
        params={"k": 1},
        params_hash="h",
        inputs={},
        outputs={},
        output_hash="o",
        package_version="0",
        started_at=now,
        finished_at=now,
        wall_time_s=0.0,
        peak_rss_bytes=1,
        device="cpu",
    )
    write_json(tmp_path / "m.json", m)
    raw = json.loads((tmp_path / "m.json").read_text())
    assert raw["_schema"] == "manifest" and raw["_schema_version"] == 1
    assert read_json(tmp_path / "m.json", Manifest) == m


def test_table_rejects_wrong_columns_and_nulls(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="columns"):
        write_table(tmp_path / "t.parquet", SumRow, {"index": [0], "value": [1.0]})
    with pytest.raises(ArtifactError, match="nulls"):
        write_table(tmp_path / "t.parquet", SumRow, {"index": [0], "value": [None], "label": ["a"]})
    assert not (tmp_path / "t.parquet").exists()


def test_zarr_rejects_inconsistent_dims_and_unknown_arrays(tmp_path: Path) -> None:
    bad = _values()
    bad["pairs"] = np.zeros((3, 2), np.int64)
    with pytest.raises(ArtifactError, match="dimension N"):
        write_zarr(tmp_path / "v.zarr", ValuesGroup, ValuesGroup(scale=1), bad)
    extra = {**_values(), "other": np.zeros(3)}
    with pytest.raises(ArtifactError, match="unknown"):
        write_zarr(tmp_path / "v.zarr", ValuesGroup, ValuesGroup(scale=1), extra)
    assert not (tmp_path / "v.zarr").exists()
    assert list(tmp_path.iterdir()) == []  # temporaries removed


def test_parquet_column_selection_still_checks_the_whole_file(tmp_path: Path) -> None:
    path = tmp_path / "t.parquet"
    write_table(path, SumRow, {"index": [0, 1], "value": [0.5, 1.5], "label": ["a", "b"]})
    table = read_table(path, SumRow, columns=("label", "index"))
    assert table.column_names == ["label", "index"]
    assert table.column("index").to_pylist() == [0, 1]
    with pytest.raises(ValueError, match="not columns of 'toy_sums'"):
        read_table(path, SumRow, columns=("index", "missing"))
    # a column that is not read is still checked against the schema (in the footer)
    full = pq.read_table(path)
    wrong = full.set_column(1, "value", full.column("value").cast("float32"))
    pq.write_table(wrong.replace_schema_metadata(full.schema.metadata), tmp_path / "w.parquet")
    with pytest.raises(ArtifactError, match="column 'value' is float"):
        read_table(tmp_path / "w.parquet", SumRow, columns=("index",))


def test_refuses_other_schema_version(tmp_path: Path) -> None:
    class ValuesV2(ValuesGroup):
        SCHEMA_VERSION: ClassVar[int] = 2

    class SumV2(SumRow):
        SCHEMA_VERSION: ClassVar[int] = 2

    write_zarr(tmp_path / "v.zarr", ValuesGroup, ValuesGroup(scale=1), _values())
    with pytest.raises(ArtifactError, match=r"schema version 1 is not readable.*reads version 2"):
        open_zarr(tmp_path / "v.zarr", ValuesV2)
    write_table(tmp_path / "t.parquet", SumRow, {"index": [0], "value": [1.0], "label": ["a"]})
    with pytest.raises(ArtifactError, match="--force"):
        read_table(tmp_path / "t.parquet", SumV2)


def test_refuses_other_schema_name_and_unstamped(tmp_path: Path) -> None:
    write_table(tmp_path / "t.parquet", SumRow, {"index": [0], "value": [1.0], "label": ["a"]})
    write_zarr(tmp_path / "v.zarr", ValuesGroup, ValuesGroup(scale=1), _values())

    class OtherGroup(ValuesGroup):
        SCHEMA_NAME: ClassVar[str] = "toy_other"

    with pytest.raises(ArtifactError, match="'toy_values' artifact where 'toy_other'"):
        open_zarr(tmp_path / "v.zarr", OtherGroup)
    table = pq.read_table(tmp_path / "t.parquet").replace_schema_metadata({})
    pq.write_table(table, tmp_path / "plain.parquet")
    with pytest.raises(ArtifactError, match="not a merg3r-flow artifact"):
        read_table(tmp_path / "plain.parquet", SumRow)


def test_truncated_artifacts_are_detected(tmp_path: Path) -> None:
    write_table(tmp_path / "t.parquet", SumRow, {"index": [0], "value": [1.0], "label": ["a"]})
    data = (tmp_path / "t.parquet").read_bytes()
    (tmp_path / "t.parquet").write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match="unreadable Parquet"):
        read_table(tmp_path / "t.parquet", SumRow)
    (tmp_path / "m.json").write_text('{"_schema": "manifest", "_sch')
    with pytest.raises(ArtifactError, match="unreadable JSON"):
        read_json(tmp_path / "m.json", Manifest)
    with pytest.raises(ArtifactError, match="missing"):
        read_table(tmp_path / "absent.parquet", SumRow)


def test_exception_mid_write_keeps_old_artifact(tmp_path: Path) -> None:
    target = tmp_path / "v.zarr"
    write_zarr(target, ValuesGroup, ValuesGroup(scale=1.0), _values(5))
    with (
        pytest.raises(RuntimeError, match="boom"),
        zarr_writer(target, ValuesGroup, ValuesGroup(scale=9.0)) as group,
    ):
        group.create_array("values", data=np.zeros(7, np.float32))
        raise RuntimeError("boom")
    group, attrs = open_zarr(target, ValuesGroup)
    assert attrs.scale == 1.0 and group["values"].shape == (5,)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.zarr"]


@pytest.mark.parametrize("kind", ["zarr", "parquet"])
def test_killed_writer_never_publishes_partial_data(tmp_path: Path, kind: str) -> None:
    """A process killed mid-write (os._exit) leaves only a temporary, which is cleaned up."""
    script = textwrap.dedent(
        f"""
        import os, sys, numpy as np
        sys.path.insert(0, {str(Path(__file__).resolve().parents[2])!r})
        from merg3r_flow.store import zarr_writer, atomic_path
        from tests.core.toy import ValuesGroup
        target = sys.argv[1]
        if {kind!r} == "zarr":
            with zarr_writer(target, ValuesGroup, ValuesGroup(scale=1.0)) as g:
                g.create_array("values", data=np.zeros(1000, np.float32), chunks=(10,))
                os._exit(9)
        else:
            with atomic_path(target) as tmp:
                with open(tmp, "wb") as f:
                    f.write(b"PAR1" + b"x" * 1000)
                    f.flush()
                    os._exit(9)
        """
    )
    target = tmp_path / ("v.zarr" if kind == "zarr" else "t.parquet")
    proc = subprocess.run([sys.executable, "-c", script, str(target)], check=False)
    assert proc.returncode == 9
    assert not target.exists()
    leftovers = [p for p in tmp_path.iterdir() if p.name.startswith(".tmp.")]
    assert leftovers, "the killed writer should have left its temporary"
    removed = clean_temporaries(tmp_path)
    assert sorted(removed) == sorted(leftovers)
    assert list(tmp_path.iterdir()) == []


def test_clean_temporaries_ignores_pids(tmp_path: Path) -> None:
    """Under the directory's lock a temporary is stale whatever its pid names now: a reused
    pid (here our own) or another node's process."""
    reused = tmp_path / f".tmp.x.zarr.{os.getpid()}.0"
    reused.mkdir()
    (reused / "chunk").write_bytes(b"x")
    old = tmp_path / ".old.y.parquet.1.3"
    old.write_bytes(b"y")
    keep = [tmp_path / "x.zarr", tmp_path / ".lock", tmp_path / ".tmp.notours"]
    keep[0].mkdir()
    for path in keep[1:]:
        path.write_bytes(b"")
    assert sorted(clean_temporaries(tmp_path)) == sorted([reused, old])
    assert sorted(tmp_path.iterdir()) == sorted(keep)


def test_atomic_path_requires_content(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="nothing was written"), atomic_path(tmp_path / "f"):
        pass


def test_array_spec_is_strict() -> None:
    with pytest.raises(ValueError):
        ArraySpec(dtype="float32", dims=("N",), colour="red")  # type: ignore[call-arg]


def test_zarr_damaged_array_metadata_is_an_artifact_error(tmp_path: Path) -> None:
    write_zarr(tmp_path / "v.zarr", ValuesGroup, ValuesGroup(scale=1.0), _values())
    (tmp_path / "v.zarr" / "values" / "zarr.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="unreadable Zarr"):
        open_zarr(tmp_path / "v.zarr", ValuesGroup)


def test_table_writer_streams_row_groups_atomically(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    from merg3r_flow.store import table_writer

    path = tmp_path / "t.parquet"
    with table_writer(path, SumRow) as out:
        for i in range(3):
            out.write(
                {"index": [2 * i, 2 * i + 1], "value": np.array([i, i + 0.5]), "label": ["a", "b"]}
            )
            assert not path.exists()  # published only at the end
        out.write({"index": [], "value": np.zeros(0), "label": []})  # empty: no row group
    assert out.rows == 6
    assert pq.ParquetFile(path).num_row_groups == 3
    assert read_table(path, SumRow).column("index").to_pylist() == list(range(6))

    with pytest.raises(RuntimeError), table_writer(tmp_path / "u.parquet", SumRow) as out:
        out.write({"index": [0], "value": np.array([1.0]), "label": ["a"]})
        raise RuntimeError("killed")
    assert not (tmp_path / "u.parquet").exists()
    assert list(tmp_path.iterdir()) == [path]  # no temporary left behind
    with (
        pytest.raises(ValueError, match="columns"),
        table_writer(tmp_path / "v.parquet", SumRow) as out,
    ):
        out.write({"index": [0]})


def test_remove_path_removes_files_links_and_folders_and_survives_an_interrupted_removal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from merg3r_flow import store
    from merg3r_flow.store import clean_temporaries, remove_path

    folder = tmp_path / "images"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "a.png").write_bytes(b"x")
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "missing")
    remove_path(folder)
    remove_path(link)
    remove_path(tmp_path / "absent")  # nothing to do
    assert not folder.exists() and not link.is_symlink()
    # killed during the removal: the name is already gone, the leftover is a swept temporary
    folder.mkdir()
    (folder / "b.png").write_bytes(b"y")

    def killed(_path: Path) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(store, "_remove", killed)
    with pytest.raises(KeyboardInterrupt):
        remove_path(folder)
    assert not folder.exists()
    monkeypatch.undo()
    assert len(clean_temporaries(tmp_path)) == 1 and list(tmp_path.iterdir()) == []


COLUMN_CASES = [
    ("int64", [3, -1, 0]),
    ("int64", np.array([1, 2, 3], np.int32)),
    ("int64", [1.0, 2.0]),  # whole floats fit an integer column
    ("int64", [4, None, 5]),
    ("int32", np.arange(5, dtype=np.int64)[::2]),  # a strided view
    ("int8", [-3, 7]),
    ("uint8", np.array([0, 255], np.uint8)),
    ("float32", [0.5, 1.25]),
    ("float64", np.linspace(0, 1, 4, dtype=np.float32)),
    ("float64", [1.5, None]),
    ("float64", []),
    ("int64", []),
    ("bool", [True, False, True, True, False, False, True, False, True]),
    ("bool", np.array([False, True])),
    ("bool", []),
    ("string", ["a", "", "çé", "subset_0001"]),
    ("string", np.array(["x", "yz"])),
    ("string", ["n", None]),
    ("string", []),
    ("list<float64>", [[1.0, 2.0], [], [3.0]]),
    ("list<float64>", np.arange(6, dtype=np.float64).reshape(2, 3)),
    ("list<float64>", [np.eye(3).reshape(-1), None]),
    ("list<int64>", [[1, 2], [3]]),
    ("list<int64>", []),
]


@pytest.mark.parametrize(("name", "values"), COLUMN_CASES)
def test_arrow_array_and_column_numpy_match_pyarrows_own_conversions(
    name: str, values: object
) -> None:
    import pyarrow as pa

    from merg3r_flow.store import _parse_arrow, arrow_array, column_numpy

    type_ = _parse_arrow(name)
    ours = arrow_array(values, type_)
    theirs = pa.array(
        list(values) if isinstance(values, np.ndarray) and values.ndim > 1 else values,
        type=type_,
    )
    assert ours.type == type_ and ours.equals(theirs), (ours, theirs)
    for column in (ours, pa.chunked_array([ours, ours]), ours.slice(1)):
        got, want = column_numpy(column), column.to_numpy(zero_copy_only=False)
        assert got.dtype == want.dtype and got.shape == want.shape
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize(
    ("name", "values"),
    [("int64", [1.5]), ("int8", [300]), ("uint8", [-1]), ("bool", [2]), ("int64", [np.nan])],
)
def test_arrow_array_refuses_a_value_its_column_cannot_hold(name: str, values: list) -> None:
    import pyarrow as pa

    from merg3r_flow.store import _parse_arrow, arrow_array

    with pytest.raises(pa.ArrowInvalid):
        arrow_array(values, _parse_arrow(name))


def test_tables_are_written_and_read_without_importing_pandas(tmp_path: Path) -> None:
    """pyarrow imports pandas on its first list or ``to_numpy`` (half a second a process)."""
    script = textwrap.dedent(
        f"""
        import sys
        from pathlib import Path
        from merg3r_flow.store import column_numpy, read_table, write_table
        from tests.core.toy import SumRow
        path = Path({str(tmp_path / "t.parquet")!r})
        write_table(path, SumRow, {{"index": [0, 1], "value": [1.5, 2.0], "label": ["a", "b"]}})
        table = read_table(path, SumRow)
        assert column_numpy(table.column("value")).tolist() == [1.5, 2.0]
        assert table.column("label").to_pylist() == ["a", "b"]
        print("pandas" in sys.modules)
        """
    )
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=root, check=True
    )
    assert out.stdout.strip() == "False", out.stderr
