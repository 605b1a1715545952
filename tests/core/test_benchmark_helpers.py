"""Helpers of the benchmark scripts that their options rely on."""

from __future__ import annotations

import argparse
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


def _manifest(path: Path, started: str, finished: str, wall: float, peak_mib: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps(
            {
                "started_at": started,
                "finished_at": finished,
                "wall_time_s": wall,
                "peak_rss_bytes": int(peak_mib * 2**20),
            }
        )
    )


def test_scale_real_resumed_stage_counts_earlier_units(bench_path: None, tmp_path: Path) -> None:
    """infer-subset stopped after unit 0 and rerun: unit 0's time (finished before the rerun
    began) is added to the rerun's; a no-op rerun keeps the entry recorded when it ran."""
    from bench_scale_real import stage_entry

    stage = tmp_path / "infer-subset"
    _manifest(stage / "subset_0000" / "manifest.json", "T10:00:00Z", "T10:05:00Z", 300.0, 900)
    _manifest(stage / "subset_0001" / "manifest.json", "T11:00:10Z", "T11:04:10Z", 240.0, 950)
    _manifest(stage / "manifest.json", "T11:00:00Z", "T11:04:20Z", 260.0, 1000)
    for p in stage.rglob("manifest.json"):  # the same day for every stamp
        p.write_text(p.read_text().replace('"T', '"2026-12-23T'))
    entry = stage_entry(tmp_path, "infer-subset", None, wall=262.0, peak_bytes=2**30)
    assert entry["s"] == 560.0  # 260 s of the last sitting + unit 0's 300 s
    assert entry["units"] == 2 and entry["units_from_earlier_sittings"] == 1
    assert entry["unit_median_s"] == 300.0 and entry["unit_peak_mib"] == 950.0
    assert entry["process_s"] == 262.0 and entry["process_peak_mib"] == 1024.0
    # rerun while fresh: the process took 2 s, the recorded numbers stay
    assert stage_entry(tmp_path, "infer-subset", entry, wall=2.0, peak_bytes=2**27) is entry
    # rerun with both units fresh (skipped): a new stage manifest, both units' times counted
    _manifest(stage / "manifest.json", "2026-12-23T12:00:00Z", "2026-12-23T12:00:09Z", 9.0, 990)
    again = stage_entry(tmp_path, "infer-subset", entry, wall=10.0, peak_bytes=2**30)
    assert again["s"] == 549.0 and again["units_from_earlier_sittings"] == 2


def test_scale_real_slopes(bench_path: None) -> None:
    from bench_scale_real import slopes
    from common import STAGES

    def row(n: int, t: float) -> dict:
        return {"n": n, "stages": {s: {"s": t * (n if s != "order" else n * n)} for s in STAGES}}

    got = slopes([row(4000, 1.0), row(1000, 1.0)])
    assert got["embed"] == 1.0 and got["order"] == 2.0
    assert slopes([row(1000, 1.0)]) == {}


def test_scale_real_report_merges_the_complete_rows_of_several_sittings(
    bench_path: None, tmp_path: Path
) -> None:
    from bench_scale_real import merged_rows

    def write(name: str, *rows: dict) -> Path:
        path = tmp_path / name
        path.write_text(json.dumps({"rows": list(rows)}))
        return path

    def row(spec: str, n: int, complete: bool, total: float) -> dict:
        return {"spec": spec, "scene": "house", "n": n, "complete": complete, "total_s": total}

    a = write("a.json", row("house:2000@x", 2000, True, 1.0), row("house:500@x", 500, True, 5))
    b = write("b.json", row("house:2000@x", 2000, True, 2.0), row("house:5000@x", 5000, False, 9))
    got = merged_rows([a, b])
    assert [(r["n"], r["total_s"], r["source"]) for r in got] == [
        (500, 5, "a.json"),
        (2000, 2.0, "b.json"),  # the later file's row; the unfinished 5,000 left out
    ]
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(SystemExit, match=r"bad\.json: not a bench_scale_real results file"):
        merged_rows([tmp_path / "bad.json"])


def test_peers_table_divides_by_the_bound_without_colmap_global(
    bench_path: None, capsys: pytest.CaptureFixture[str]
) -> None:
    """With only the exhaustive-COLMAP bound, our ratio is printed as an upper bound; with
    COLMAP global present, its time is the divisor."""
    from bench_peers import print_tables

    ours = {"scene": "s", "images": 10, "method": "ours", "total_s": 50.0, "peak_mib": 1.0}
    bound = {
        "scene": "s",
        "images": 10,
        "method": "colmap-bound",
        "bound": True,
        "total_s": 200.0,
        "peak_mib": 1.0,
        "settings": {"sample_pairs": 6, "num_pairs": 45},
    }
    text = print_tables([ours, bound])
    assert "<= 0.25 (bound)" in text and ">= 200.0" in text
    glob = {**bound, "method": "colmap-global", "bound": False, "total_s": 100.0}
    assert "| 0.5 |" in print_tables([ours, glob])


def test_subset_pair_variants_parse_and_select(bench_path: None) -> None:
    np = pytest.importorskip("numpy")
    pytest.importorskip("pycolmap")
    from bench_subset_pairs import parse_variant, variant_pairs

    assert parse_variant("mapper=global,ignore=0,ba=colmap") == {
        "mapper": "global", "ignore": False, "ba": "colmap", "k": None, "w": None,
    }  # fmt: skip
    v = parse_variant("k=2,w=1")  # the rest from the backend's defaults
    assert v["mapper"] == "incremental" and v["ignore"] is True and (v["k"], v["w"]) == (2, 1)
    assert v["ba"] == "auto"
    with pytest.raises(SystemExit, match="terms are"):
        parse_variant("pairs=all")
    with pytest.raises(SystemExit, match="light or colmap"):
        parse_variant("ba=heavy")
    with pytest.raises(SystemExit, match="incremental or global"):
        parse_variant("mapper=hierarchical")
    # 6 images on two clusters of descriptors: retrieval stays inside each cluster, the window
    # along the order adds the neighbours (and its long-range steps)
    d = np.array([[1, 0], [1, 0.1], [1, 0.2], [0, 1], [0.1, 1], [0.2, 1]], float)
    assert len(variant_pairs(parse_variant("mapper=incremental"), d)) == 15
    retrieval = {tuple(p) for p in variant_pairs(parse_variant("k=2"), d).tolist()}
    assert retrieval == {(0, 1), (0, 2), (1, 2), (3, 4), (3, 5), (4, 5)}
    both = {tuple(p) for p in variant_pairs(parse_variant("k=2,w=1"), d).tolist()}
    assert both - retrieval == {(2, 3), (1, 3), (2, 4), (0, 4), (1, 5)}  # steps 1, 2 and 4


def test_align_e2e_rows_replace_their_configuration_and_keep_the_rest(
    bench_path: None, tmp_path: Path
) -> None:
    from bench_align_e2e import _write

    def row(n: int, align: str, ate: float) -> dict:
        return {"frames": n, "partition": "p", "noise": "mild", "align": align, "ate": ate}

    out = tmp_path / "r" / "out.json"
    kept = [row(200, "pose_graph", 1.0), row(200, "no-links", 2.0)]
    args = argparse.Namespace(sizes=[200, 2000])
    _write(out, args, [{"run": 1}], kept, [row(200, "no-links", 3.0), row(2000, "no-links", 4.0)])
    data = json.loads(out.read_text())
    assert [(r["frames"], r["align"], r["ate"]) for r in data["rows"]] == [
        (200, "pose_graph", 1.0),
        (200, "no-links", 3.0),
        (2000, "no-links", 4.0),
    ]
    assert data["runs"] == [{"run": 1}] and not out.with_name(out.name + ".tmp").exists()


def test_align_e2e_rejects_an_unknown_configuration(
    bench_path: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    import bench_align_e2e

    monkeypatch.setattr("sys.argv", ["bench_align_e2e.py", "--configs", "spiral:mild"])
    with pytest.raises(SystemExit, match="--configs spiral:mild: expected PARTITION:NOISE"):
        bench_align_e2e.main()


def test_keypoints_rejects_a_bad_budget(bench_path: None, monkeypatch: pytest.MonkeyPatch) -> None:
    import bench_keypoints

    monkeypatch.setattr(
        "sys.argv", ["bench_keypoints.py", "--scenes", "temple_ring", "--keypoints", "4"]
    )
    with pytest.raises(SystemExit, match="--keypoints 4: expected 'default' or a count >= 8"):
        bench_keypoints.main()


def test_keypoints_resume_skips_the_runs_it_holds(
    bench_path: None,
    shared_data: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import bench_keypoints

    out = tmp_path / "k.json"
    row = {
        "scene": "temple_ring", "images": 16, "keypoints": "default", "repeat": 1,
        "features_per_image": 1489.0, "total_s": 9.8, "stages": {"infer-subset": {"s": 2.2}},
        "observations": 8489, "registered": 16, "auc30": 97.53, "ate": 0.00229, "load": 0.98,
    }  # fmt: skip
    out.write_text(json.dumps({"rows": [row]}))

    def run_one(*_args: object) -> dict:
        raise AssertionError("a row already in --out was run again")

    monkeypatch.setattr(bench_keypoints, "run_one", run_one)
    monkeypatch.setattr(
        "sys.argv",
        ["bench_keypoints.py", "--scenes", "temple_ring", "--keypoints", "default", "--resume",
         "--out", str(out), "--keep", str(tmp_path / "ws")],
    )  # fmt: skip
    bench_keypoints.main()
    assert "| temple_ring | default | 1 | 1489 | 9.8 | 2.2 | 8489 | 16/16 | 97.53 |" in (
        capsys.readouterr().out
    )


def test_subset_pairs_maps_variants_of_a_real_subset_and_keeps_them_on_rerun(
    bench_path: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The script end to end on a 16-frame orbit (one subset): its saving backend stops the
    real backend just before mapping (a signature change of ``Backend._map`` once broke it),
    each variant keeps its own pairs and maps, and a rerun keeps the rows it holds."""
    pytest.importorskip("pycolmap")
    import bench_subset_pairs

    from merg3r_flow.cli.app import build_app, run_cli
    from merg3r_flow.synth import SynthOptions, generate

    data = tmp_path / "data"
    generate(SynthOptions(scene="room", num_frames=16, width=320, height=240, seed=1), data)
    w = tmp_path / "w"
    app = build_app()
    assert run_cli(app, ["embed", str(w), "--images", str(data / "images")]) == 0
    assert run_cli(app, ["order", str(w)]) == 0
    assert run_cli(app, ["partition", str(w)]) == 0
    out = tmp_path / "rows.json"
    argv = [
        "bench_subset_pairs.py", "--workspace", str(w), "--subset", "0", "--reference",
        str(data), "--root", str(tmp_path / "root"), "--out", str(out),
        "--variants", "k=4", "mapper=global,k=4",
    ]  # fmt: skip
    monkeypatch.setattr("sys.argv", argv)
    bench_subset_pairs.main()
    first = json.loads(out.read_text())
    assert first["matched"]["pairs"] == 120  # every pair of the 16 matched once
    rows = {r["variant"]: r for r in first["rows"]}
    assert set(rows) == {"k=4", "mapper=global,k=4"}
    for r in rows.values():
        assert 16 * 4 // 2 <= r["pairs"] < 120
        assert r["models"] and r["models"][0] >= 12 and r["auc30"] > 50
    monkeypatch.setattr("sys.argv", [*argv[:-2], "k=4"])
    bench_subset_pairs.main()  # the row is kept, not mapped again
    again = json.loads(out.read_text())
    assert again["rows"] == [rows["k=4"]]


def test_peers_mapping_limit_keeps_a_finished_map_and_stops_a_long_one(
    bench_path: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--colmap-map-limit``: a mapping that finishes inside the limit runs in its own process
    and is scored as without a limit; one that does not is stopped, and its row is a lower
    bound with no accuracy, printed as not finished."""
    pytest.importorskip("pycolmap")
    from bench_peers import _colmap_map_limited, print_tables, run_colmap

    from merg3r_flow.synth import SynthOptions, generate

    data = tmp_path / "data"
    generate(SynthOptions(scene="room", num_frames=12, width=320, height=240, seed=1), data)
    names = sorted(p.name for p in (data / "images").iterdir())
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    out = tmp_path / "colmap"
    [row] = run_colmap(data, out, ["colmap-global-ourpairs"], 1, pairs, map_limit_s=600)
    assert not row.get("unfinished") and row["registered"] >= 10 and row["auc30"] > 50
    mapping = row["stages"]["global-mapping-ourpairs"]
    assert 0 < mapping["s"] < row["total_s"] and mapping["peak_mib"] > 0
    stopped = _colmap_map_limited(
        tmp_path / "stopped", out / "ourpairs.db", data / "images", "global", 1, "m", 0.01
    )
    assert stopped["unfinished"] and stopped["model"] is None
    assert stopped["stage"]["s"] >= 0.01 and stopped["map_limit_s"] == 0.01
    unfinished = {**row, "scene": "s", "images": 12, "unfinished": True, "map_limit_s": 0.01}
    text = print_tables([unfinished])
    assert "not finished: mapping stopped after 0.01 s" in text and ">= " in text


def test_peers_limited_mapping_that_fails_raises_with_its_log(
    bench_path: None, tmp_path: Path
) -> None:
    """A mapping child that fails inside the limit (here: no database) is an error naming its
    log, not a row that looks stopped or empty."""
    pytest.importorskip("pycolmap")
    from bench_peers import _colmap_map_limited

    (tmp_path / "images").mkdir()
    with pytest.raises(RuntimeError, match=r"m failed .*m\.log"):
        _colmap_map_limited(
            tmp_path / "out", tmp_path / "none.db", tmp_path / "images", "global", 1, "m", 600
        )
