"""The paper's ablations on a synthetic scene with the ``simulated`` backend.

One synthetic scene (default: room orbit, 200 frames at 160x120, shuffled names) is rendered,
``embed`` (``aliked-vlad``) and ``order`` run once in a base workspace, and every
configuration below runs in its own copy through ``merg3r run`` subprocesses (so each stage's
manifest holds its own time and peak memory) with ``infer-subset`` on the ``simulated``
backend (ground truth with its default errors: 1 deg RMS rotation, 0.01 scene scales RMS
centre, 2% focal, 2% smooth + 1% per-pixel depth, each subset in a random Sim(3) gauge) and
SIFT matching (ALIKED + LightGlue is minutes per scene on a CPU):

- splitting (Table "splitting strategy"): ``partition.strategy`` = ``interleave`` (the
  paper's), ``sliding`` (VGGT-Long style windows), ``graph`` (similarity-graph clustering),
  each with subset size T and overlap O, then the whole default pipeline (k-NN "graph" pairs,
  Adam BA); each is also scored right after ``align`` (its "w/o BA" result);
- BA variants (Table "bundle adjustment", interleave partition): ``w/o BA`` (the aligned
  cameras), ``BA, pseudo-video pairs`` (``match.pairs=pseudo_video``), ``BA, graph pairs``
  (the default k-NN rule), ``BA, Ceres`` (``bundle-adjust.solver=ceres`` on the graph pairs).

Variants that share a prefix of stages share it by copying the workspace (the stages already
run are fresh in the copy): ``pseudo_video`` starts from the interleave workspace after
``align``, ``ceres`` from the one after ``track``. Every configuration is scored with ``merg3r
eval`` against the exact ground truth: ATE (scene units, after a Sim(3) fit), RRE (deg) and
RTE of consecutive video frames, AUC@30, RRA@5, registered fraction; plus the time and peak
memory of each stage (from ``W/<stage>/manifest.json``) and the wall time of the run.

Usage:
    .venv/bin/python benchmarks/bench_ablations.py --quick        # the 200-frame scene
    .venv/bin/python benchmarks/bench_ablations.py [--frames 1000] [--scene house]
        [--width 320 --height 240] [--subset-size 100] [--overlap 5] [--keep DIR]

Full mode (no ``--quick``): 1000 frames at 320x240 with T = 100. Prints the tables and
writes JSON (default benchmarks/results/bench_ablations.json).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from common import STAGES, merg3r, write_results

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "bench_ablations.json"
MIB = 2**20
STRATEGIES = ["interleave", "sliding", "graph"]


def run_measured(cmd: list[str], log: Path) -> tuple[float, int]:
    """Run ``cmd`` in a fresh process (output appended to ``log``); (wall s, peak RSS bytes)."""
    start = time.perf_counter()
    with log.open("a") as fh:
        fh.write("$ " + " ".join(cmd) + "\n")
        fh.flush()
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        _pid, status, usage = os.wait4(proc.pid, 0)
    rc = os.waitstatus_to_exitcode(status)
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({rc}):\n{log.read_text()[-3000:]}")
    return time.perf_counter() - start, int(usage.ru_maxrss) * 1024


class Scene:
    """The rendered dataset and the settings every configuration shares."""

    def __init__(self, data: Path, base_settings: dict[str, Any], log: Path) -> None:
        self.data = data
        self.base = base_settings
        self.log = log

    def run(self, ws: Path, settings: dict[str, Any], upto: str | None = None) -> float:
        """``merg3r run`` on ``ws`` with the shared settings plus ``settings``; wall s."""
        # a partial model is a result to score, not a failure of the benchmark
        cmd = [*merg3r(), "run", str(self.data / "images"), "-w", str(ws), "--accept-partial"]
        for key, value in {**self.base, **settings}.items():
            cmd += ["--set", f"{key}={value}"]
        if upto is not None:
            cmd += ["--upto", upto]
        wall, _peak = run_measured(cmd, self.log)
        return wall

    def evaluate(self, ws: Path) -> dict[str, Any]:
        """``merg3r eval`` (export model when there is one, else the aligned cameras)."""
        run_measured([*merg3r(), "eval", str(ws), "-r", str(self.data)], self.log)
        m = json.loads((ws / "eval" / "metrics.json").read_text())
        cam = m["cameras"]
        traj = cam.get("trajectory") or {}
        return {
            "registered": f"{m['num_registered']}/{m['num_reference_images']}",
            "ate": traj.get("ate"),
            "rre_deg": traj.get("rre"),
            "rte": traj.get("rte"),
            "auc30": cam["auc"]["AUC@30"],
            "rra5": cam["rra"]["RRA@5"],
            "rta5": cam["rta"]["RTA@5"],
        }


def stage_costs(ws: Path, stages: list[str]) -> dict[str, dict[str, float]]:
    """Per stage: seconds and peak RSS MiB from the stage manifests."""
    out = {}
    for stage in stages:
        path = ws / stage / "manifest.json"
        if path.is_file():
            m = json.loads(path.read_text())
            out[stage] = {
                "s": round(float(m["wall_time_s"]), 2),
                "peak_mib": round(float(m["peak_rss_bytes"]) / MIB, 1),
            }
    return out


def summary_of(ws: Path, stage: str) -> dict[str, Any]:
    """The manifest summary of a stage (scalar entries only)."""
    path = ws / stage / "manifest.json"
    if not path.is_file():
        return {}
    summary = json.loads(path.read_text()).get("summary", {})
    return {k: v for k, v in summary.items() if isinstance(v, int | float | str)}


def copy_ws(src: Path, dst: Path) -> Path:
    """A copy of a workspace (without its eval folder)."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("eval"))
    return dst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="200 frames at 160x120, T=40")
    parser.add_argument("--scene", default="room")
    parser.add_argument("--trajectory", default=None, help="orbit, walk or random")
    parser.add_argument("--frames", type=int, default=None)
    parser.add_argument("--width", type=int, default=None)
    parser.add_argument("--height", type=int, default=None)
    parser.add_argument("--subset-size", type=int, default=None)
    parser.add_argument("--overlap", type=int, default=5)
    parser.add_argument("--embed", default="aliked-vlad", help="embed backend")
    parser.add_argument("--strategies", nargs="+", default=STRATEGIES, choices=STRATEGIES)
    parser.add_argument("--keep", type=Path, default=None, help="keep workspaces in DIR")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    frames = args.frames or (200 if args.quick else 1000)
    width = args.width or (160 if args.quick else 320)
    height = args.height or (120 if args.quick else 240)
    subset = args.subset_size or (40 if args.quick else 100)
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_ablations_"))
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    def stamp(msg: str) -> None:
        print(f"[{time.perf_counter() - start:6.0f} s] {msg}", flush=True)

    splits: list[dict[str, Any]] = []
    bas: list[dict[str, Any]] = []
    prefix: dict[str, Any] = {}

    def checkpoint() -> None:
        save(args, splits, bas, prefix, frames, width, height, subset, start, final=False)

    try:
        from merg3r_flow.synth import SynthOptions, generate

        data = root / "data"
        if not (data / "gt" / "scene.json").is_file():
            opts: dict[str, Any] = {
                "scene": args.scene,
                "num_frames": frames,
                "width": width,
                "height": height,
                "texture_size": 256,
                "cloud_points": 5000,
            }
            if args.trajectory:
                opts["trajectory"] = args.trajectory
            generate(SynthOptions(**opts), data, overwrite=True)
        stamp(f"rendered {frames} frames of {args.scene} at {width}x{height}")
        base_settings: dict[str, Any] = {
            "embed.descriptor": args.embed,
            "partition.subset_size": subset,
            "partition.overlap": args.overlap,
            "infer-subset.backend": "simulated",
            "embed.features": "sift",
            "export.dense": "false",
        }
        scene = Scene(data, base_settings, root / "runs.log")
        base = root / "base"
        scene.run(base, {}, upto="order")
        stamp("embed + order")
        prefix = stage_costs(base, ["embed", "order"])
        aligned: dict[str, Path] = {}
        full: dict[str, Path] = {}
        for strategy in args.strategies:
            ws = copy_ws(base, root / f"split_{strategy}")
            cfg = {"partition.strategy": strategy}
            t_align = scene.run(ws, cfg, upto="align")
            no_ba = scene.evaluate(ws)
            if strategy == "interleave":
                aligned[strategy] = copy_ws(ws, root / "interleave_aligned")
            t_rest = scene.run(ws, cfg)
            with_ba = scene.evaluate(ws)
            full[strategy] = ws
            part = summary_of(ws, "partition")
            splits.append(
                {
                    "strategy": strategy,
                    "subsets": part.get("num_subsets", part.get("subsets")),
                    "no_ba": no_ba,
                    "ba": with_ba,
                    "stages": stage_costs(ws, STAGES[2:]),
                    "run_s": round(t_align + t_rest, 1),
                }
            )
            checkpoint()
            stamp(
                f"split {strategy}: w/o BA ATE {no_ba['ate']:.4f} RRE {no_ba['rre_deg']:.3f}; "
                f"BA ATE {with_ba['ate']:.4f} RRE {with_ba['rre_deg']:.3f}"
            )
        if "interleave" in full:
            inter = next(r for r in splits if r["strategy"] == "interleave")
            ws_graph = full["interleave"]
            bas.append(
                {
                    "variant": "w/o BA (aligned cameras)",
                    **inter["no_ba"],
                    "stages": {k: inter["stages"][k] for k in ("align",) if k in inter["stages"]},
                }
            )
            ws_pv = copy_ws(aligned["interleave"], root / "ba_pseudo_video")
            cfg = {"partition.strategy": "interleave", "match.pairs": "pseudo_video"}
            scene.run(ws_pv, cfg)
            bas.append(
                {
                    "variant": "BA, pseudo-video pairs",
                    **scene.evaluate(ws_pv),
                    "pairs": summary_of(ws_pv, "match"),
                    "stages": stage_costs(ws_pv, ["match", "track", "bundle-adjust"]),
                }
            )
            checkpoint()
            stamp("BA pseudo-video")
            bas.append(
                {
                    "variant": "BA, graph pairs (default)",
                    **inter["ba"],
                    "pairs": summary_of(ws_graph, "match"),
                    "stages": stage_costs(ws_graph, ["match", "track", "bundle-adjust"]),
                }
            )
            ws_ceres = copy_ws(ws_graph, root / "ba_ceres")
            cfg = {"partition.strategy": "interleave", "bundle-adjust.solver": "ceres"}
            scene.run(ws_ceres, cfg)
            bas.append(
                {
                    "variant": "BA, Ceres (graph pairs)",
                    **scene.evaluate(ws_ceres),
                    "stages": stage_costs(ws_ceres, ["match", "track", "bundle-adjust"]),
                }
            )
            stamp("BA Ceres")
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    text = save(args, splits, bas, prefix, frames, width, height, subset, start, final=True)
    print(text)
    print(f"total {time.perf_counter() - start:.0f} s; wrote {args.out}")


def save(
    args: argparse.Namespace,
    splits: list[dict[str, Any]],
    bas: list[dict[str, Any]],
    prefix: dict[str, Any],
    frames: int,
    width: int,
    height: int,
    subset: int,
    start: float,
    *,
    final: bool,
) -> str:
    """Write the JSON results so far (after every configuration); returns the tables."""
    text = tables(splits, bas, frames, width, height, subset, args.overlap)
    write_results(
        args.out,
        args,
        complete=final,
        scene={
            "scene": args.scene,
            "frames": frames,
            "width": width,
            "height": height,
            "subset_size": subset,
            "overlap": args.overlap,
        },
        embed_order=prefix,
        total_seconds=round(time.perf_counter() - start, 1),
        splitting=splits,
        bundle_adjustment=bas,
        table=text,
    )
    return text


def _f(v: Any, digits: int = 4) -> str:
    return "-" if v is None else f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def tables(
    splits: list[dict[str, Any]],
    bas: list[dict[str, Any]],
    frames: int,
    width: int,
    height: int,
    subset: int,
    overlap: int,
) -> str:
    """Markdown tables of both ablations."""
    lines = [
        f"Splitting strategy ({frames} frames at {width}x{height}, T={subset}, O={overlap}, "
        "simulated backend):",
        "",
        "| strategy | subsets | w/o BA: ATE · RRE · RTE | with BA: ATE · RRE · RTE | AUC@30 "
        "(BA) | registered | run s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in splits:
        a, b = r["no_ba"], r["ba"]
        lines.append(
            f"| {r['strategy']} | {_f(r['subsets'])} | {_f(a['ate'])} · {_f(a['rre_deg'])} · "
            f"{_f(a['rte'])} | {_f(b['ate'])} · {_f(b['rre_deg'])} · {_f(b['rte'])} | "
            f"{_f(b['auc30'])} | {b['registered']} | {r['run_s']:.0f} |"
        )
    lines += [
        "",
        "Bundle adjustment (interleave):",
        "",
        "| variant | ATE | RRE (deg) | RTE | AUC@30 | RRA@5 | match s | BA s | BA peak MiB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in bas:
        st = r.get("stages", {})
        lines.append(
            f"| {r['variant']} | {_f(r['ate'])} | {_f(r['rre_deg'])} | {_f(r['rte'])} | "
            f"{_f(r['auc30'])} | {_f(r['rra5'])} | {_f(st.get('match', {}).get('s'))} | "
            f"{_f(st.get('bundle-adjust', {}).get('s'))} | "
            f"{_f(st.get('bundle-adjust', {}).get('peak_mib'))} |"
        )
    lines += ["", "| configuration | stage: seconds (peak MiB) |", "|---|---|"]
    for r in splits:
        costs = ", ".join(f"{k} {v['s']:.1f} ({v['peak_mib']:.0f})" for k, v in r["stages"].items())
        lines.append(f"| split {r['strategy']} | {costs} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
