"""Helpers of the benchmark scripts that their options rely on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


@pytest.fixture()
def bench_path(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the scripts import their sibling `common`


def test_backend_spec_carries_typed_options(bench_path: None) -> None:
    from bench_ordering_quality import parse_backend_spec

    assert parse_backend_spec("histogram") == ("histogram", {})
    name, opts = parse_backend_spec("aliked-vlad@max_side=384+device=cpu")
    assert name == "aliked-vlad" and opts == {"max_side": 384, "device": "cpu"}
    with pytest.raises(SystemExit, match="not key=value"):
        parse_backend_spec("aliked-vlad@max_side")


def test_scaling_merge_adds_missing_sizes_only(bench_path: None, tmp_path: Path) -> None:
    from bench_scaling import merge_rows

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"rows": [{"n": 100, "v": "a"}, {"n": 5000, "v": "a"}]}))
    b.write_text(json.dumps({"rows": [{"n": 500, "v": "b"}, {"n": 100, "v": "b"}]}))
    rows = merge_rows([{"n": 1000, "v": "now"}], [a, b])
    assert [(r["n"], r["v"], r.get("from")) for r in rows] == [
        (100, "a", "a.json"),
        (500, "b", "b.json"),
        (1000, "now", None),
        (5000, "a", "a.json"),
    ]
