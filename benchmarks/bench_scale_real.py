"""The real default pipeline at scale: each stage's time and peak memory versus N, the accuracy
before and after bundle adjustment, and the COLMAP peers on the same image pairs.

For every scene spec ``SCENE:N`` a synthetic scene is rendered at ``--size`` (default 640x480,
textured, names shuffled, exact ground truth; ``house`` is a closed walk-through that returns
to its start, i.e. a loop; ``room`` an orbit; ``SCENE/TRAJECTORY:N`` picks another path). Then
the nine stages run with their true defaults (nothing set but embed's ``--images``), each as its
own ``merg3r <stage> W`` process, so that a stage's manifest peak RSS is its own. Per stage:
``wall_time_s`` and ``peak_rss_bytes`` of ``W/<stage>/manifest.json`` and the process's own wall
time and peak RSS (``ru_maxrss`` of the process and the workers it waited for); for
``infer-subset`` also its number of units, their median time and their largest peak (one unit
must stay flat in N). At the end: ``merg3r eval`` of the exported model (registered, AUC@30,
RRA/RTA@5, ATE; point accuracy/completion of ``export/dense.ply``) and the same camera metrics
of ``align``'s cameras, before tracks and bundle adjustment.

Peers (``--peers``), in one worker process of ``bench_peers.py`` after ours, on the same images:
``colmap-global-ourpairs`` and ``colmap-hierarchical-ourpairs`` (COLMAP SIFT, matching of the
candidate pairs of our ``match`` stage, global or hierarchical mapping), ``colmap-bound`` (a lower
bound on exhaustive COLMAP: see ``bench_peers.py``) and ``colmap-global`` (exhaustive; hours at
N = 500 here, so not a default).

Resume: everything lives under ``--root`` (rendered scenes, workspaces, COLMAP databases), and
``--out`` is rewritten after every stage. Rerunning the same command continues where it stopped:
a finished stage reruns as a no-op and keeps the numbers recorded when it ran; ``infer-subset``
adds the units that finished in earlier sittings (their own manifests) to the last sitting's
time (a unit stopped midway counts only its finished rerun); the COLMAP worker keeps the stages
it finished (a stage stopped midway starts over).

Usage:
    .venv/bin/python benchmarks/bench_scale_real.py --quick   # house:60, house:120 at 320x240
    .venv/bin/python benchmarks/bench_scale_real.py [--scenes house:1000 room:1000 house:2000]
        [--size 640x480] [--peers colmap-global-ourpairs colmap-hierarchical-ourpairs
        colmap-bound] [--root DIR] [--out FILE]

Prints tables, writes JSON (default ``benchmarks/results/bench_scale_real.json``) and, per
scene with at least two sizes, log-log plots next to it (``<out stem>_<scene>_time.png`` and
``_memory.png``, one line per stage and a line of slope 1).

Sizes measured in different sittings or commits, each in its own results file, are tabulated
and plotted together without running anything:

    .venv/bin/python benchmarks/bench_scale_real.py --report A.json B.json --out C.json

(the complete rows of every file, a later file's row replacing an earlier one of the same scene
and size; each row keeps the file it came from in ``source``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from bench_peers import evaluate, our_pairs, prepare_scene, run_colmap, run_measured
from bench_scaling import plot
from bench_scaling import table as stage_table
from common import STAGES, infer_units, merg3r, unit_stats, write_results

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "bench_scale_real.json"
MIB = 2**20
DEFAULT_SCENES = ["house:1000", "room:1000", "house:2000", "room:2000", "house:5000", "room:5000"]
QUICK_SCENES = ["house:60", "house:120"]
PEERS = [
    "colmap-global-ourpairs",
    "colmap-hierarchical-ourpairs",
    "colmap-bound",
    "colmap-global",
]
DEFAULT_PEERS = PEERS[:3]


def _time(stamp: str) -> datetime:
    return datetime.fromisoformat(stamp.replace("Z", "+00:00"))


def stage_entry(
    ws: Path, stage: str, earlier: dict[str, Any] | None, wall: float, peak_bytes: int
) -> dict[str, Any]:
    """The numbers of one stage that has just been run (``wall``, ``peak_bytes``: its process).

    ``earlier``: the entry recorded by an earlier sitting; kept as it is when the manifest is
    still the one it was read from (the stage was fresh, so this run was a no-op). A new entry
    takes the manifest's time and peak, the process's, and for ``infer-subset`` its units: the
    time of the units that finished before this sitting's run began is added to the stage's
    (their work was not redone), and ``units``, ``unit_median_s``, ``unit_peak_mib`` describe
    every unit.
    """
    m = json.loads((ws / stage / "manifest.json").read_text())
    if earlier is not None and earlier.get("finished_at") == m["finished_at"]:
        return earlier
    entry: dict[str, Any] = {
        "s": round(float(m["wall_time_s"]), 2),
        "peak_mib": round(float(m["peak_rss_bytes"]) / MIB, 1),
        "process_s": round(wall, 2),
        "process_peak_mib": round(peak_bytes / MIB, 1),
        "finished_at": m["finished_at"],
    }
    if stage == "infer-subset":
        units = infer_units(ws)
        began = _time(m["started_at"])
        before = [u for u in units if _time(u["finished_at"]) < began]
        entry["s"] = round(entry["s"] + sum(float(u["wall_time_s"]) for u in before), 2)
        entry["units_from_earlier_sittings"] = len(before)
        entry.update(unit_stats(units))
    return entry


def camera_metrics(ws: Path, data: Path) -> dict[str, Any]:
    """AUC@30, RRA/RTA@5 and ATE of ``align``'s cameras (before tracks and bundle adjustment)."""
    from merg3r_flow.eval.evaluate import EvalOptions, evaluate
    from merg3r_flow.io.reference import load_reference
    from merg3r_flow.results import aligned_cameras

    res = evaluate(load_reference(data), aligned_cameras(ws), options=EvalOptions())
    cam = res.cameras
    return {
        "registered": res.num_registered,
        "auc30": round(cam.auc["AUC@30"], 2),
        "rra5": round(cam.rra["RRA@5"], 2),
        "rta5": round(cam.rta["RTA@5"], 2),
        "ate": cam.trajectory.ate if cam.trajectory is not None else None,
    }


def slopes(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Per stage, the log-log slope of time versus N between the smallest and largest N of
    ``rows`` (one scene, complete rows): 1 is linear."""
    rows = sorted(rows, key=lambda r: r["n"])
    if len(rows) < 2:
        return {}
    a, b = rows[0], rows[-1]
    out = {}
    for stage in STAGES:
        ta, tb = a["stages"][stage]["s"], b["stages"][stage]["s"]
        if ta > 0 and tb > 0:
            out[stage] = round(math.log(tb / ta) / math.log(b["n"] / a["n"]), 2)
    return out


def run_ours(row: dict[str, Any], data: Path, ws: Path, save: Any) -> None:
    """Every stage in its own process (fresh ones are no-ops), then the evaluation."""
    ws.mkdir(parents=True, exist_ok=True)
    for stage in STAGES:  # each stage's output in its own log beside the workspace
        extra = ["--images", str(data / "images")] if stage == "embed" else []
        wall, peak = run_measured([*merg3r(), stage, str(ws), *extra], ws.parent / f"{stage}.log")
        entry = stage_entry(ws, stage, row["stages"].get(stage), wall, peak)
        row["stages"][stage] = entry
        print(
            f"  {row['scene']} {stage}: {entry['s']:.1f} s, {entry['peak_mib']:.0f} MiB", flush=True
        )
        save()
    if "aligned" not in row:
        row["aligned"] = camera_metrics(ws, data)
    if "final" not in row:
        row["final"] = evaluate(ws, data, None, ws / "export" / "dense.ply")
    row["total_s"] = round(sum(e["s"] for e in row["stages"].values()), 1)
    row["total_process_s"] = round(sum(e["process_s"] for e in row["stages"].values()), 1)
    row["complete"] = True
    save()


def accuracy_table(rows: list[dict[str, Any]]) -> str:
    """Markdown: per scene ours (aligned, then final) and each peer."""
    lines = [
        "| scene | N | method | registered | AUC@30 | RRA@5 | RTA@5 | ATE | acc. / compl. "
        "| total s | vs fastest peer |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def f(v: Any, digits: int = 4) -> str:
        return "-" if v is None else (f"{v:.{digits}g}" if isinstance(v, float) else str(v))

    for r in rows:
        if not r.get("complete"):
            continue
        n, a, e = r["n"], r["aligned"], r["final"]
        mapped = [
            p
            for p in r.get("peers", [])
            if "error" not in p and not p.get("bound") and not p.get("unfinished")
        ]
        fastest = min((p["total_s"] for p in mapped), default=None)
        ratio = f(r["total_s"] / fastest, 3) if fastest else "-"
        lines.append(
            f"| {r['scene']} | {n} | ours, aligned (before BA) | {a['registered']}/{n} | "
            f"{f(a['auc30'])} | {f(a['rra5'])} | {f(a['rta5'])} | {f(a['ate'], 3)} | - | - | - |"
        )
        pts = f"{f(e.get('accuracy'), 3)} / {f(e.get('completion'), 3)}"
        lines.append(
            f"| {r['scene']} | {n} | **ours** | {e['registered']}/{n} | {f(e['auc30'])} | "
            f"{f(e['rra5'])} | {f(e.get('rta5'))} | {f(e['ate'], 3)} | {pts} | "
            f"{r['total_s']:.0f} | {ratio} |"
        )
        for p in r.get("peers", []):
            if "error" in p:
                lines.append(f"| {r['scene']} | {n} | {p['method']} | failed: {p['error'][:80]} |")
            elif p.get("bound"):
                lines.append(
                    f"| {r['scene']} | {n} | {p['method']} | - | - | - | - | - | - | "
                    f">= {p['total_s']:.0f} | ours <= {f(r['total_s'] / p['total_s'], 3)} |"
                )
            elif p.get("unfinished"):
                lines.append(
                    f"| {r['scene']} | {n} | {p['method']} (mapping stopped after "
                    f"{p['map_limit_s']:g} s) | - | - | - | - | - | - | >= {p['total_s']:.0f} | "
                    f"ours <= {f(r['total_s'] / p['total_s'], 3)} |"
                )
            else:
                pts = f"{f(p.get('accuracy'), 3)} / {f(p.get('completion'), 3)}"
                lines.append(
                    f"| {r['scene']} | {n} | {p['method']} | {p['registered']}/{n} | "
                    f"{f(p['auc30'])} | {f(p.get('rra5'))} | {f(p.get('rta5'))} | "
                    f"{f(p.get('ate'), 3)} | {pts} | {p['total_s']:.0f} | - |"
                )
    return "\n".join(lines)


def merged_rows(paths: list[Path]) -> list[dict[str, Any]]:
    """The complete rows of the results files ``paths``, one per ``spec`` (scene, N, size): a
    later file's row replaces an earlier one's. Each row gets ``source``, its file's name."""
    by_spec: dict[str, dict[str, Any]] = {}
    for path in paths:
        try:
            rows = json.loads(path.read_text())["rows"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            message = f"--report {path}: not a bench_scale_real results file ({exc})"
            raise SystemExit(message) from None
        for row in rows:
            if row.get("complete"):
                by_spec[row["spec"]] = {**row, "source": path.name}
    return sorted(by_spec.values(), key=lambda r: (r["scene"], r["n"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="house:60 and house:120 at 320x240")
    parser.add_argument("--scenes", nargs="+", default=None, help="SCENE[/TRAJECTORY]:N specs")
    parser.add_argument("--size", default=None, help="WxH (default 640x480; --quick 320x240)")
    parser.add_argument("--peers", nargs="*", default=DEFAULT_PEERS, choices=PEERS)
    parser.add_argument("--colmap-threads", type=int, default=-1)
    parser.add_argument("--colmap-sample-images", type=int, default=64)
    parser.add_argument(
        "--colmap-map-limit",
        type=float,
        default=None,
        help="stop a COLMAP mapping after this many seconds (its row: a lower bound)",
    )
    parser.add_argument(
        "--root",
        type=Path,
        default=Path("/tmp/merg3r_scale_real"),
        help="scenes, workspaces and COLMAP databases (kept: a rerun resumes from them)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument(
        "--report",
        type=Path,
        nargs="+",
        default=None,
        help="only tabulate and plot the complete rows of these results files (into --out)",
    )
    args = parser.parse_args()
    if args.report:
        rows = merged_rows(args.report)
        for r in rows:
            print(f"{r['spec']}: {r['source']}")
        text = report(rows, args.out)
        write_results(args.out, args, rows=rows, table=text)
        print(f"wrote {args.out}")
        return
    scenes = args.scenes or (QUICK_SCENES if args.quick else DEFAULT_SCENES)
    size = args.size or ("320x240" if args.quick else "640x480")
    args.root.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    if args.out.is_file():
        rows = json.loads(args.out.read_text())["rows"]
        print(f"resuming: {len(rows)} rows from {args.out}", flush=True)
    by_spec = {r["spec"]: r for r in rows}
    start = time.perf_counter()

    def save() -> None:
        write_results(args.out, args, rows=rows, table="")

    for spec in scenes:
        scene, _, n = spec.rpartition(":")
        if not scene or not n.isdigit():
            raise SystemExit(f"{spec}: expected SCENE[/TRAJECTORY]:N, e.g. house:1000")
        key = f"{spec}@{size}"
        label, data, num = prepare_scene(f"synth:{scene}:{n}:{size}", args.root)
        row = by_spec.get(key)
        if row is None:
            row = {"spec": key, "scene": scene, "n": num, "size": size, "stages": {}}
            row["load_at_start"] = [round(v, 2) for v in os.getloadavg()]
            rows.append(row)
            by_spec[key] = row
        base = args.root / key.replace(":", "_").replace("/", "_").replace("@", "_")
        if not row.get("complete"):
            run_ours(row, data, base / "ours", save)
        done = {p["method"] for p in row.get("peers", []) if "error" not in p}
        todo = [p for p in args.peers if p not in done]
        if todo:
            pairs = our_pairs(base / "ours")
            peer_rows = run_colmap(
                data,
                base / "colmap",
                todo,
                args.colmap_threads,
                pairs,
                args.colmap_sample_images,
                resume=True,
                map_limit_s=args.colmap_map_limit,
            )
            kept = [p for p in row.get("peers", []) if p["method"] in done]
            row["peers"] = kept + peer_rows
            save()
        print(f"[{time.perf_counter() - start:7.0f} s] {label} done", flush=True)

    text = report(rows, args.out)
    write_results(
        args.out, args, total_seconds=round(time.perf_counter() - start, 1), rows=rows, table=text
    )
    print(f"wrote {args.out}")


def report(rows: list[dict[str, Any]], out: Path) -> str:
    """Print and return the tables; write the plots of every scene with two or more sizes."""
    parts = [accuracy_table(rows)]
    complete = [r for r in rows if r.get("complete")]
    for scene in sorted({r["scene"] for r in complete}):
        mine = sorted((r for r in complete if r["scene"] == scene), key=lambda r: r["n"])
        parts.append(f"\n{scene} ({mine[0]['size']}), per stage: seconds · peak MiB\n")
        parts.append(stage_table(mine))
        if len(mine) >= 2:
            s = slopes(mine)
            parts.append(
                f"\nlog-log slope of time, N = {mine[0]['n']} to {mine[-1]['n']}: "
                + ", ".join(f"{k} {v}" for k, v in s.items())
            )
            plot(mine, out.parent, f"{out.stem}_{scene.replace('/', '_')}")
    text = "\n".join(parts)
    print(text)
    return text


if __name__ == "__main__":
    main()
