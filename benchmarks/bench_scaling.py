"""Time and peak memory of every stage versus the number of images N, with PNG plots.

For each N a synthetic room orbit (shuffled names) is rendered, then each of the nine stages
runs as its own ``merg3r <stage>`` subprocess (so each stage's manifest peak RSS is that
stage's alone, not the leftovers of an earlier stage in the same process) with the
``simulated`` geometry backend, SIFT matching, subset size T and overlap O fixed for all N.
Per stage the table reports ``wall_time_s`` and ``peak_rss_bytes`` of ``W/<stage>/manifest.json``;
for ``infer-subset`` also the largest peak of one subset unit
(``W/infer-subset/subset_KKKK/manifest.json``), which must stay flat in N (the stage's own
number covers all its units run one after the other in one process). Embedding uses
``--embed`` (default ``histogram``: ``aliked-vlad`` costs about 0.3 s per image on this CPU and
would dominate every other stage; its scaling is linear in N either way).

Usage:
    .venv/bin/python benchmarks/bench_scaling.py --quick      # N = 100, 200, 400 at 96x72
    .venv/bin/python benchmarks/bench_scaling.py [--sizes 100 500 1000 5000]
        [--width 160 --height 120] [--subset-size 100] [--embed aliked-vlad] [--keep DIR]
    .venv/bin/python benchmarks/bench_scaling.py --merge A.json B.json --out C.json  # replot

Prints a table, writes JSON (default benchmarks/results/bench_scaling.json) and two plots next
to it: ``<out stem>_time.png`` and ``<out stem>_memory.png`` (log-log, one line per
stage, a dashed line of slope 1 for reference).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from common import STAGES, infer_units, merg3r, unit_stats, write_results

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "bench_scaling.json"
MIB = 2**20


def run_cli(args: list[str], log: Path) -> float:
    """Run one CLI command in a fresh process (output appended to ``log``); its wall time."""
    cmd = [*merg3r(), *args]
    start = time.perf_counter()
    with log.open("a") as fh:
        fh.write("$ " + " ".join(cmd) + "\n")
        fh.flush()
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False).returncode
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({rc}):\n{log.read_text()[-3000:]}")
    return time.perf_counter() - start


def stage_args(stage: str, data: Path, args: argparse.Namespace) -> list[str]:
    """The options of one stage command in this benchmark."""
    if stage == "embed":
        return ["--images", str(data / "images"), "--backend", args.embed, "--features", "sift"]
    if stage == "partition":
        return ["--subset-size", str(args.subset_size), "--overlap", str(args.overlap)]
    if stage == "infer-subset":
        return ["--backend", "simulated"]
    return []


def measure(n: int, root: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Render N frames, run every stage, read the manifests."""
    from merg3r_flow.synth import SynthOptions, generate

    data, ws = root / f"data_{n}", root / f"ws_{n}"
    t0 = time.perf_counter()
    generate(
        SynthOptions(
            scene="room",
            num_frames=n,
            width=args.width,
            height=args.height,
            texture_size=64,
            cloud_points=2000,
        ),
        data,
        overwrite=True,
    )
    render_s = time.perf_counter() - t0
    log = root / f"run_{n}.log"
    row: dict[str, Any] = {"n": n, "render_s": round(render_s, 1), "stages": {}}
    for stage in STAGES:
        wall = run_cli([stage, str(ws), *stage_args(stage, data, args)], log)
        m = json.loads((ws / stage / "manifest.json").read_text())
        entry = {
            "s": round(float(m["wall_time_s"]), 3),
            "process_s": round(wall, 2),
            "peak_mib": round(float(m["peak_rss_bytes"]) / MIB, 1),
        }
        if stage == "infer-subset":
            entry.update(unit_stats(infer_units(ws)))
        row["stages"][stage] = entry
        print(f"  N={n} {stage}: {entry}", flush=True)
    shutil.rmtree(data, ignore_errors=True)
    shutil.rmtree(ws, ignore_errors=True)
    return row


def plot(rows: list[dict[str, Any]], out_dir: Path, stem: str = "bench_scaling") -> list[Path]:
    """Log-log plots of time and peak memory per stage versus N: ``<stem>_time.png`` and
    ``<stem>_memory.png`` in ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [r["n"] for r in rows]
    paths = []
    for key, label, name in (
        ("s", "wall time (s)", f"{stem}_time.png"),
        ("peak_mib", "peak RSS (MiB)", f"{stem}_memory.png"),
    ):
        fig, ax = plt.subplots(figsize=(7, 5))
        for stage in STAGES:
            ax.plot(ns, [r["stages"][stage][key] for r in rows], marker="o", label=stage)
        if key == "peak_mib":
            ax.plot(
                ns,
                [r["stages"]["infer-subset"]["unit_peak_mib"] for r in rows],
                marker="s",
                linestyle=":",
                color="black",
                label="infer-subset (one unit)",
            )
        first = rows[0]["stages"]["bundle-adjust"][key]
        ax.plot(ns, [first * n / ns[0] for n in ns], "k--", alpha=0.4, label="slope 1")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("images N")
        ax.set_ylabel(label)
        ax.set_title(f"merg3r stages vs N ({label})")
        ax.legend(fontsize=7, ncol=2)
        ax.grid(True, which="both", alpha=0.3)
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per stage, seconds and peak MiB per N."""
    ns = [r["n"] for r in rows]
    head = "| stage | " + " | ".join(f"N={n}: s · MiB" for n in ns) + " |"
    lines = [head, "|---|" + "---|" * len(ns)]
    for stage in STAGES:
        cells = [
            f"{r['stages'][stage]['s']:.2f} · {r['stages'][stage]['peak_mib']:.0f}" for r in rows
        ]
        lines.append(f"| {stage} | " + " | ".join(cells) + " |")
    cells = [
        f"{r['stages']['infer-subset']['unit_median_s']:.2f} · "
        f"{r['stages']['infer-subset']['unit_peak_mib']:.0f}"
        for r in rows
    ]
    lines.append("| infer-subset, one unit (median s · max MiB) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def merge_rows(rows: list[dict[str, Any]], files: list[Path]) -> list[dict[str, Any]]:
    """``rows`` plus the rows of earlier result ``files`` for sizes not yet present (the first
    file holding a size wins; each borrowed row names its file in ``from``), sorted by N."""
    out = list(rows)
    seen = {r["n"] for r in out}
    for path in files:
        earlier = json.loads(Path(path).read_text())["rows"]
        out += [{**r, "from": Path(path).name} for r in earlier if r["n"] not in seen]
        seen |= {r["n"] for r in earlier}
    return sorted(out, key=lambda r: r["n"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 100, 200, 400 at 96x72")
    parser.add_argument("--sizes", type=int, nargs="+", default=None)
    parser.add_argument("--width", type=int, default=None)
    parser.add_argument("--height", type=int, default=None)
    parser.add_argument("--subset-size", type=int, default=None)
    parser.add_argument("--overlap", type=int, default=5)
    parser.add_argument("--embed", default="histogram")
    parser.add_argument("--keep", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument(
        "--merge",
        type=Path,
        nargs="+",
        default=[],
        help="earlier result files whose rows join this run's in the table and plots (each "
        "row keeps its own file's conditions); with --merge and no --sizes nothing is measured",
    )
    args = parser.parse_args()
    if args.sizes is None and not args.merge:
        args.sizes = [100, 200, 400] if args.quick else [100, 500, 1000, 5000]
    args.sizes = args.sizes or []
    args.width = args.width or (96 if args.quick else 160)
    args.height = args.height or (72 if args.quick else 120)
    args.subset_size = args.subset_size or (40 if args.quick else 100)
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_scaling_"))
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    rows = []
    try:
        for n in args.sizes:
            rows.append(measure(n, root, args))
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)
    rows = merge_rows(rows, args.merge)
    text = table(rows)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    pngs = plot(rows, args.out.parent, args.out.stem)
    write_results(
        args.out,
        args,
        total_seconds=round(time.perf_counter() - start, 1),
        rows=rows,
        plots=[p.name for p in pngs],
        table=text,
    )
    print(f"wrote {args.out} and {', '.join(str(p) for p in pngs)}")


if __name__ == "__main__":
    main()
