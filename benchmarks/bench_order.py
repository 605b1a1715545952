"""Benchmark of the order engine (and the partition that follows) on synthetic trajectories.

Each case runs in a fresh subprocess so that its peak RSS is its own. Descriptors vary smoothly
along a random 3D walk (:func:`merg3r_flow.ordering.synthetic.trajectory_descriptors`), with 1 %
random distractors added. Prints a table and writes benchmarks/results/bench_order.json.

Usage: python benchmarks/bench_order.py [--sizes 1000 5000 20000] [--dim 384] [--sparse-too]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "bench_order.json"


def run_case(n: int, dim: int, dense_max_n: int) -> dict[str, float | int | str]:
    from merg3r_flow.ordering import OrderOptions, order_images
    from merg3r_flow.ordering.synthetic import trajectory_descriptors
    from merg3r_flow.partitioning import PartitionOptions, partition_sequence

    x, rank = trajectory_descriptors(n, dim=dim, seed=0)
    n_out = max(1, n // 100)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(n_out, dim)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    allx = np.vstack([x, d])
    t0 = time.perf_counter()
    res = order_images(allx, OrderOptions(dense_max_n=dense_max_n))
    t_order = time.perf_counter() - t0
    truth_out = set(range(n, n + n_out))
    found = set(res.outliers.tolist())
    kept_scene = res.path[res.path < n]
    steps = np.abs(np.diff(rank[kept_scene]))
    t0 = time.perf_counter()
    part = partition_sequence(res.path, PartitionOptions(), similarity=None)
    t_part = time.perf_counter() - t0
    return {
        "n": n + n_out,
        "dim": dim,
        "representation": res.representation,
        "order_s": round(t_order, 2),
        **{f"{k}_s": round(v, 2) for k, v in res.timings.items()},
        "partition_s": round(t_part, 3),
        "subsets": len(part.subsets),
        "path_weight": round(res.path_weight, 3),
        "upper_bound": round(res.upper_bound, 3),
        "gap_pct": round(100 * res.gap, 4),
        "moves": res.moves,
        "median_true_step": float(np.median(steps)),
        "frac_true_step_le5": round(float(np.mean(steps <= 5)), 4),
        "outlier_recall": round(len(found & truth_out) / len(truth_out), 4),
        "outlier_false_pos": len(found - truth_out),
        "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20000])
    ap.add_argument("--dim", type=int, default=384)
    ap.add_argument("--sparse-too", action="store_true", help="also force the sparse path")
    ap.add_argument("--case", nargs=3, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(run_case(*args.case)))
        return
    cases = [(n, args.dim, 30_000) for n in args.sizes]
    if args.sparse_too:
        cases += [(n, args.dim, 1) for n in args.sizes]
    rows = []
    for n, dim, dmax in cases:
        cmd = [sys.executable, __file__, "--case", str(n), str(dim), str(dmax)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    cols = [
        "n",
        "representation",
        "order_s",
        "similarity_s",
        "outliers_s",
        "path_s",
        "bound_s",
        "gap_pct",
        "median_true_step",
        "frac_true_step_le5",
        "outlier_recall",
        "outlier_false_pos",
        "peak_rss_gib",
    ]
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(str(r.get(c, "")) for c in cols))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
