"""Bundle adjustment at scale: our Levenberg-Marquardt (the default, at most 20 iterations) and
Adam (the paper's 300 steps), both on the paper's objective, against pycolmap's
Levenberg-Marquardt (Ceres).

Synthetic problems of about 10k, 50k, 200k and 1M observations (a ring of cameras around a unit
ball of points, tracks of about 12 observations, 0.5 px noise, start perturbed by 0.5 deg, 1 %
of the ring radius and 3 % focal; see ``merg3r_flow.bundle.synthetic``). Each solver runs in a
fresh subprocess, so the peak resident memory (``merg3r_flow.resources.ResourceMonitor``,
above the process's RSS before the solve) is the solve's own. Reported: solve time, peak memory,
mean/median reprojection error before and after, RMS rotation (deg) and centre (ring radii)
error after a Sim(3) fit to the truth, and the first logged Adam step whose mean error is within
1 % of Ceres' final one.

Run from the repository root: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_bundle.py
[--sizes 10000,50000] [--solvers adam,lm,ceres] [--device cuda] [--threads N] [--out F]``
(torch threads default to 1: on a small shared machine more threads oversubscribe the cores;
Ceres uses all cores; lm is numpy and scipy, on their default threads). Writes
benchmarks/results/bench_bundle.json unless ``--out``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

#: (observations target, cameras); points = target / 12, view angle 180 * 12 / cameras.
CASES: dict[int, int] = {10_000: 40, 50_000: 100, 200_000: 250, 1_000_000: 500}
TRACK_LENGTH = 12


def problem(target: int):
    from merg3r_flow.bundle.synthetic import synthetic_problem

    cameras = CASES[target]
    return synthetic_problem(
        cameras, target // TRACK_LENGTH, view_angle_deg=180.0 * TRACK_LENGTH / cameras, seed=0
    )


def single(target: int, solver: str, device: str, threads: int) -> dict:
    """One solve (run in a subprocess); returns its row."""
    import numpy as np
    import torch

    from merg3r_flow.bundle import BAOptions, bundle_adjust
    from merg3r_flow.bundle.synthetic import pose_errors, synthetic_problem
    from merg3r_flow.resources import ResourceMonitor, current_rss_bytes

    torch.set_num_threads(threads)
    syn = problem(target)
    p = syn.problem
    # warm up (library initialisation is not the solve's memory)
    bundle_adjust(synthetic_problem(4, 50).problem, BAOptions(solver=solver, iterations=2),
                  device=device)  # fmt: skip
    rss0 = current_rss_bytes()
    t0 = time.perf_counter()
    with ResourceMonitor(interval=0.02) as mon:
        r = bundle_adjust(p, BAOptions(solver=solver), device=device)
    total = time.perf_counter() - t0
    k = r.obs_kept
    rot, pos = pose_errors(r.state.cam_from_world, syn.cam_from_world)
    rot0, pos0 = pose_errors(p.cam_from_world, syn.cam_from_world)
    return {
        "observations": p.num_observations, "cameras": p.num_cameras, "points": p.num_points,
        "solver": solver, "device": r.device, "iterations": r.iterations,
        "solve_s": round(r.wall_time_s, 3), "total_s": round(total, 3),
        "ceres_solver_s": r.info.get("ceres_solve_s"),
        "peak_rss_mib": round((mon.peak_rss_bytes - rss0) / 2**20, 1),
        "peak_gpu_mib": None if mon.peak_gpu_bytes is None else round(mon.peak_gpu_bytes / 2**20),
        "mean_before_px": round(float(np.mean(r.error_before[k])), 4),
        "mean_after_px": round(float(np.mean(r.error_after[k])), 4),
        "median_after_px": round(float(np.median(r.error_after[k])), 4),
        "rms_after_px": round(float(np.sqrt(np.mean(r.error_after[k] ** 2))), 4),
        "rot_err_deg": [round(rot0, 4), round(rot, 4)],
        "centre_err": [round(pos0 / 4.0, 5), round(pos / 4.0, 5)],
        "history": [(h["iteration"], round(h["mean_error"], 4)) for h in r.history],
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default=",".join(str(s) for s in CASES))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--solvers", default="adam,lm,ceres")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results"
                        / "bench_bundle.json")  # fmt: skip
    parser.add_argument("--single", nargs=2, metavar=("SIZE", "SOLVER"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.single:
        row = single(int(args.single[0]), args.single[1], args.device, args.threads)
        print("ROW " + json.dumps(row))
        return
    rows = []
    header = (f"{'obs':>9} {'cams':>5} {'pts':>7} {'solver':>6} {'it':>4} {'solve s':>8} "
              f"{'peak MiB':>9} {'before':>7} {'mean':>7} {'median':>7} {'rot deg':>8} "
              f"{'adam it to ceres+1%':>19}")  # fmt: skip
    print(header)
    for size in (int(s) for s in args.sizes.split(",")):
        pair = {}
        for solver in args.solvers.split(","):
            device = args.device if solver == "adam" else "cpu"
            cmd = [sys.executable, __file__, "--single", str(size), solver, "--device", device,
                   "--threads", str(args.threads)]  # fmt: skip
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            pair[solver] = json.loads(
                next(ln for ln in out.splitlines() if ln.startswith("ROW "))[4:]
            )
        reach = None
        if "ceres" in pair and "adam" in pair:
            target = pair["ceres"]["mean_after_px"] * 1.01
            reach = next((it for it, e in pair["adam"]["history"] if e <= target), None)
            pair["adam"]["iterations_to_ceres_plus_1pct"] = reach
        for solver, row in pair.items():
            rows.append(row)
            print(f"{row['observations']:>9} {row['cameras']:>5} {row['points']:>7} "
                  f"{solver:>6} {row['iterations']:>4} {row['solve_s']:>8.2f} "
                  f"{row['peak_rss_mib']:>9.1f} {row['mean_before_px']:>7.3f} "
                  f"{row['mean_after_px']:>7.4f} {row['median_after_px']:>7.4f} "
                  f"{row['rot_err_deg'][1]:>8.4f} "
                  f"{str(reach) if solver == 'adam' else '':>19}", flush=True)  # fmt: skip
    import pycolmap
    import torch

    info = {
        "machine": platform.processor() or platform.machine(), "cpus": _cpus(),
        "torch": torch.__version__, "torch_threads": args.threads, "pycolmap": pycolmap.__version__,
        "device": args.device, "noise_px": 0.5, "track_length": TRACK_LENGTH,
        "note": "peak_rss_mib is the solve's RSS growth over the process before it; solve_s "
                "includes building the problem (Ceres: the pycolmap Reconstruction, in Python), "
                "ceres_solver_s is Ceres' solve alone",
    }  # fmt: skip
    out = args.out
    for row in rows:
        row.pop("history", None)
    out.write_text(json.dumps({"rows": rows, "info": info}, indent=2) + "\n")
    print(f"wrote {out}")


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


if __name__ == "__main__":
    main()
