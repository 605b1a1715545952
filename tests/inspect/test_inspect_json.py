"""``merg3r inspect``: the JSON document, checked against the artifacts read independently."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

from merg3r_flow.inspect.artifacts import describe_artifact, value_range
from merg3r_flow.pipeline import default_pipeline
from merg3r_flow.schemas.registry import artifact_schemas

from .conftest import FRAMES, cli


def _strict(text: str) -> object:
    def refuse(name: str) -> object:
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def inspect_json(capsys: pytest.CaptureFixture[str], w: Path, *stage: str) -> dict:
    capsys.readouterr()
    code = cli("inspect", w, *stage, "--json")
    out = capsys.readouterr()
    assert code == 0, out.err
    doc = _strict(out.out)
    assert isinstance(doc, dict)
    return doc


def test_every_contract_is_inspected() -> None:
    stages = default_pipeline().stages
    covered = {a.schema for spec in stages for a in spec.outputs if a.schema}
    # read by inspect through the manifest / eval paths; jobs.json belongs to no stage
    names = {"manifest", "metrics", "slurm_jobs"}
    missing = [s.SCHEMA_NAME for s in artifact_schemas() if s not in covered]
    assert sorted(missing) == sorted(names)
    assert all(spec.outputs for spec in stages)


def test_value_range_counts_nonfinite() -> None:
    got = value_range(np.array([1.0, np.nan, -2.0, np.inf], dtype=np.float32))
    assert got == {"min": -2.0, "max": 1.0, "nonfinite": 2}
    assert value_range(np.array([np.nan])) == {"min": None, "max": None, "nonfinite": 1}
    assert value_range(np.array([True, False])) == {"min": 0, "max": 1, "nonfinite": 0}


def test_inspect_json_matches_the_artifacts(
    workspace: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = inspect_json(capsys, workspace)
    names = default_pipeline().names
    assert [s["stage"] for s in doc["stages"]] == names
    by = {s["stage"]: s for s in doc["stages"]}
    for s in doc["stages"]:
        assert s["state"] == "fresh", (s["stage"], s["reason"])
        assert s["summary_error"] is None and s["manifest_error"] is None
        assert all(a["ok"] for a in s["artifacts"]), s["artifacts"]
        manifest = json.loads((workspace / s["stage"] / "manifest.json").read_text())
        assert s["manifest"]["wall_time_s"] == manifest["wall_time_s"]
        assert s["manifest"]["peak_rss_bytes"] == manifest["peak_rss_bytes"]
        assert s["manifest"]["params"] == manifest["params"]
        assert {a["path"] for a in s["artifacts"]} == set(manifest["outputs"])

    # embed: the catalogue's rows and the descriptors' shape and ranges
    embed = by["embed"]
    assert embed["summary"]["images"] == FRAMES
    art = {a["path"]: a for a in embed["artifacts"]}
    assert art["catalog.parquet"]["rows"] == FRAMES
    ids = next(c for c in art["catalog.parquet"]["columns"] if c["name"] == "image_id")
    assert (ids["min"], ids["max"], ids["type"]) == (0, FRAMES - 1, "int64")
    desc = zarr.open_group(str(workspace / "embed" / "descriptors.zarr"), mode="r")
    arrays = {x["name"]: x for x in art["descriptors.zarr"]["arrays"]}
    assert arrays["descriptors"]["shape"] == list(desc["descriptors"].shape)
    assert arrays["descriptors"]["dtype"] == "float32"
    assert arrays["descriptors"]["max"] == pytest.approx(float(np.max(desc["descriptors"][:])))

    # order: outliers as in order.parquet
    order = pq.read_table(workspace / "order" / "order.parquet").to_pylist()
    outliers = sorted(r["image_id"] for r in order if r["is_outlier"])
    summary = by["order"]["summary"]
    assert sorted(o["image_id"] for o in summary["outlier_images"]) == outliers
    assert summary["outliers"] == len(outliers)
    assert all(o["reason"] for o in summary["outlier_images"])

    # partition: sizes and pairwise overlaps
    subsets = pq.read_table(workspace / "partition" / "subsets.parquet").to_pylist()
    members: dict[int, set[int]] = {}
    for r in subsets:
        members.setdefault(r["subset_id"], set()).add(r["image_id"])
    summary = by["partition"]["summary"]
    assert summary["sizes"] == {str(k): len(v) for k, v in members.items()}
    shared = {
        (a, b): len(members[a] & members[b])
        for a in members
        for b in members
        if a < b and members[a] & members[b]
    }
    assert {(p["subset_a"], p["subset_b"]): p["shared"] for p in summary["shared_pairs"]} == shared

    # infer-subset: registered frames per subset
    per = by["infer-subset"]["summary"]["per_subset"]
    assert len(per) == len(members)
    for entry in per:
        group = zarr.open_group(
            str(workspace / "infer-subset" / entry["unit"] / "prediction.zarr"), mode="r"
        )
        assert entry["registered"] == int(np.sum(group["registered"][:]))
        assert entry["frames"] == group["registered"].shape[0]
    # distinct images: a frame shared by two subsets counts once (the manifest says the same)
    inspected = by["infer-subset"]["summary"]
    stage = by["infer-subset"]["manifest"]["summary"]
    ids = {i for m in members.values() for i in m}
    assert inspected["images"] == stage["images"] == len(ids)
    assert inspected["subset_frames"] == stage["subset_frames"] == sum(map(len, members.values()))
    assert inspected["subset_frames"] > inspected["images"]  # the overlaps
    assert inspected["registered_images"] == stage["registered_images"] <= len(ids)

    # align: fallbacks and residuals as in align/pairs.parquet
    pairs = pq.read_table(workspace / "align" / "pairs.parquet").to_pylist()
    summary = by["align"]["summary"]
    assert summary["pairs"] == len(pairs)
    assert summary["fallbacks"] == sum(p["fallback"] for p in pairs)
    assert [(p["subset_a"], p["subset_b"], p["reason"]) for p in summary["per_pair"]] == [
        (p["subset_a"], p["subset_b"], p["reason"]) for p in pairs
    ]
    assert summary["fallbacks"] == by["align"]["manifest"]["summary"]["fallbacks"]

    # match: verified ratio
    mp = pq.read_table(workspace / "match" / "pairs.parquet")
    raw = sum(mp.column("raw_matches").to_pylist())
    verified = sum(mp.column("verified_matches").to_pylist())
    summary = by["match"]["summary"]
    assert (summary["raw_matches"], summary["verified_matches"]) == (raw, verified)
    assert summary["verified_ratio"] == pytest.approx(verified / raw)

    # track: the length histogram adds up to the tracks and their observations
    lengths = pq.read_table(workspace / "track" / "tracks.parquet").column("length").to_pylist()
    hist = by["track"]["summary"]["length_histogram"]
    assert sum(hist.values()) == len(lengths)
    assert hist == {str(k): lengths.count(k) for k in sorted(set(lengths))}
    assert sum(int(k) * v for k, v in hist.items()) == len(
        pq.read_table(workspace / "track" / "observations.parquet")
    )

    # bundle-adjust: errors before / after from stats.json
    stats = json.loads((workspace / "bundle-adjust" / "stats.json").read_text())
    summary = by["bundle-adjust"]["summary"]
    assert summary["error_before_px"] == stats["before"]
    assert summary["error_after_px"] == stats["after"]

    # export: the PLY artifacts are described with their vertex count
    art = {a["path"]: a for a in by["export"]["artifacts"]}
    assert art["dense.ply"]["rows"] == by["export"]["summary"]["dense_points"]
    assert art["sparse"]["kind"] == "colmap" and art["sparse"]["content"]["files"]

    # eval metrics
    metrics = json.loads((workspace / "eval" / "metrics.json").read_text())
    assert doc["eval"]["registered"] == metrics["num_registered"]
    assert doc["eval"]["AUC@30"] == pytest.approx(metrics["cameras"]["auc"]["AUC@30"])


def test_inspect_one_stage_and_the_terminal_tables(
    workspace: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = inspect_json(capsys, workspace, "track")
    assert [s["stage"] for s in doc["stages"]] == ["track"]
    assert doc["eval"] is None
    assert cli("inspect", workspace, "match") == 0
    out = capsys.readouterr().out
    for text in ("match", "fresh", "pairs.parquet", "verified_ratio", "keypoints"):
        assert text in out
    assert cli("inspect", workspace, "nosuchstage") == 2
    assert "unknown stage 'nosuchstage'" in capsys.readouterr().err


def test_damaged_and_missing_artifacts_are_reported(
    workspace_copy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = workspace_copy
    (w / "align" / "pairs.parquet").write_bytes(b"not a parquet file")
    (w / "match" / "pairs.parquet").write_bytes(b"broken")
    import shutil

    shutil.rmtree(w / "export")
    doc = inspect_json(capsys, w)
    by = {s["stage"]: s for s in doc["stages"]}

    align = by["align"]
    assert align["state"] == "stale" and "pairs.parquet" in align["reason"]
    bad = {a["path"]: a for a in align["artifacts"]}
    assert not bad["pairs.parquet"]["ok"]
    assert "unreadable Parquet" in bad["pairs.parquet"]["error"]
    assert bad["subsets.parquet"]["ok"] and bad["cameras.parquet"]["ok"]
    assert "pairs.parquet" in align["summary_error"]

    match = {a["path"]: a for a in by["match"]["artifacts"]}
    assert not match["pairs.parquet"]["ok"]
    assert "unreadable Parquet" in match["pairs.parquet"]["error"]
    assert by["match"]["summary_error"] is not None

    assert by["export"]["state"] == "missing"
    assert by["export"]["artifacts"] == [] and by["export"]["summary"] is None
    assert by["embed"]["state"] == "fresh" and by["embed"]["summary_error"] is None

    # the terminal view shows the same errors instead of failing
    assert cli("inspect", w) == 0
    out = capsys.readouterr().out
    assert "unreadable Parquet" in out and "missing" in out


def test_describe_artifact_of_an_unknown_file(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    got = describe_artifact(tmp_path, "embed", "notes.txt")
    assert (got["kind"], got["ok"], got["bytes"], got["schema"]) == ("file", True, 5, None)
    gone = describe_artifact(tmp_path, "embed", "catalog.parquet")
    assert not gone["ok"] and "missing" in gone["error"]
