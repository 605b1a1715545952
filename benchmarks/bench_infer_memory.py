"""Benchmark: peak memory of one ``infer-subset`` call does not grow with the dataset size N.

For each N a synthetic room dataset (96x72 pixels, 64-texel textures, a small reference cloud)
is rendered, then ``merg3r embed --descriptor tiny``, ``order`` and ``partition --subset-size T``
run in a scratch workspace, and ``merg3r infer-subset --subset 0 --backend simulated`` runs
``--repeats`` times, each in a fresh process (``--force``), so the process peak is that call's
alone. Recorded per call: the unit manifest's ``peak_rss_bytes`` and ``wall_time_s``
(``infer-subset/subset_0000/manifest.json``) and the whole process's maximum RSS (``/usr/bin/time
-v``, else ``os.wait4``). The table shows medians over the repeats and their ratio to the
smallest N. Target: ratio <= 1.10 at equal T. Writes benchmarks/results/bench_infer_memory.json.

Usage: ``python benchmarks/bench_infer_memory.py [--sizes 200 1000 5000] [--subset-size 100]
[--repeats 2] [--keep DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "bench_infer_memory.json"
TIME_BIN = Path("/usr/bin/time")
WIDTH, HEIGHT = 96, 72
MIB = 2**20


def merg3r() -> list[str]:
    """The CLI, as the interpreter running this benchmark sees it."""
    exe = Path(sys.executable).with_name("merg3r")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "merg3r_flow.cli"]


def run_cli(args: list[str]) -> None:
    subprocess.run([*merg3r(), *args], check=True, capture_output=True, text=True)


def run_measured(args: list[str]) -> tuple[int, str]:
    """Run the CLI in a fresh process; return (max RSS of that process in bytes, how measured)."""
    cmd = [*merg3r(), *args]
    if TIME_BIN.is_file():
        proc = subprocess.run(
            [str(TIME_BIN), "-v", *cmd], capture_output=True, text=True, check=False
        )
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        match = re.search(r"Maximum resident set size \(kbytes\):\s*(\d+)", proc.stderr)
        if match:
            return int(match.group(1)) * 1024, "/usr/bin/time -v"
    proc2 = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _pid, status, usage = os.wait4(proc2.pid, 0)
    proc2.returncode = os.waitstatus_to_exitcode(status)
    if proc2.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed")
    return int(usage.ru_maxrss) * 1024, "os.wait4"


def prepare(n: int, subset_size: int, root: Path) -> tuple[Path, dict[str, float]]:
    """Render the dataset and run embed, order and partition; return the workspace and times."""
    from merg3r_flow.synth import SynthOptions, generate

    data, ws = root / f"data_{n}", root / f"ws_{n}"
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    opts = SynthOptions(
        scene="room",
        num_frames=n,
        width=WIDTH,
        height=HEIGHT,
        texture_size=64,
        cloud_points=2000,
    )
    generate(opts, data, overwrite=True)
    times["synth_s"] = round(time.perf_counter() - t0, 2)
    steps = {
        "embed": ["embed", str(ws), "--images", str(data / "images"), "--descriptor", "tiny"],
        "order": ["order", str(ws)],
        "partition": [
            "partition",
            str(ws),
            "--subset-size",
            str(subset_size),
            "--overlap",
            "5",
        ],
    }
    for name, args in steps.items():
        t0 = time.perf_counter()
        run_cli(args)
        times[f"{name}_s"] = round(time.perf_counter() - t0, 2)
    return ws, times


def measure(n: int, subset_size: int, repeats: int, root: Path) -> dict[str, Any]:
    ws, times = prepare(n, subset_size, root)
    calls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        proc_rss, how = run_measured(
            ["infer-subset", str(ws), "--subset", "0", "--backend", "simulated", "--force"]
        )
        elapsed = time.perf_counter() - t0
        manifest = json.loads((ws / "infer-subset" / "subset_0000" / "manifest.json").read_text())
        calls.append(
            {
                "unit_peak_rss_bytes": int(manifest["peak_rss_bytes"]),
                "unit_wall_time_s": float(manifest["wall_time_s"]),
                "process_max_rss_bytes": proc_rss,
                "process_wall_s": round(elapsed, 3),
                "frames": manifest.get("summary", {}).get("frames"),
                "measured_with": how,
            }
        )
    subsets = json.loads((ws / "partition" / "manifest.json").read_text()).get("summary", {})

    def med(key: str) -> float:
        return float(statistics.median(c[key] for c in calls))

    return {
        "n": n,
        "subset_size": subset_size,
        "subset_0_frames": calls[0]["frames"],
        "resolution": f"{WIDTH}x{HEIGHT}",
        "unit_peak_rss_mib": round(med("unit_peak_rss_bytes") / MIB, 1),
        "process_max_rss_mib": round(med("process_max_rss_bytes") / MIB, 1),
        "unit_wall_time_s": round(med("unit_wall_time_s"), 3),
        "process_wall_s": round(med("process_wall_s"), 3),
        "prepare": times,
        "partition_summary": subsets,
        "calls": calls,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 1000, 5000])
    parser.add_argument("--subset-size", type=int, default=100, help="T of the partition")
    parser.add_argument("--repeats", type=int, default=2, help="infer-subset calls per N")
    parser.add_argument("--keep", type=Path, default=None, help="keep data and workspaces here")
    args = parser.parse_args()
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        root = args.keep
    else:
        root = Path(tempfile.mkdtemp(prefix="bench_infer_memory_"))
    rows = []
    try:
        for n in args.sizes:
            rows.append(measure(n, args.subset_size, args.repeats, root))
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "calls"}), flush=True)
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    base = rows[0]
    for r in rows:
        r["ratio_unit_rss"] = round(r["unit_peak_rss_mib"] / base["unit_peak_rss_mib"], 3)
        r["ratio_process_rss"] = round(r["process_max_rss_mib"] / base["process_max_rss_mib"], 3)
    header = (
        f"{'N':>6} {'T':>4} {'unit peak RSS MiB':>18} {'process max RSS MiB':>20} "
        f"{'unit wall s':>11} {'process wall s':>14} {'ratio unit':>10} {'ratio proc':>10}"
    )
    print(header)
    for r in rows:
        print(
            f"{r['n']:>6} {r['subset_size']:>4} {r['unit_peak_rss_mib']:>18.1f} "
            f"{r['process_max_rss_mib']:>20.1f} {r['unit_wall_time_s']:>11.3f} "
            f"{r['process_wall_s']:>14.3f} {r['ratio_unit_rss']:>10.3f} "
            f"{r['ratio_process_rss']:>10.3f}"
        )
    worst = max(max(r["ratio_unit_rss"], r["ratio_process_rss"]) for r in rows)
    verdict = "PASS" if worst <= 1.10 else "FAIL"
    print(f"largest ratio to N={base['n']}: {worst:.3f} (target <= 1.10): {verdict}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "target_ratio": 1.10,
                "largest_ratio": worst,
                "verdict": verdict,
                "repeats": args.repeats,
                "rows": rows,
            },
            indent=2,
        )
        + "\n"
    )


if __name__ == "__main__":
    main()
