"""Benchmark: the dense export's time and peak memory against the number of frames N.

Each N runs in a fresh process (so its peak RSS is its own). The frames are fabricated: N
cameras on a circle inside an 8 x 6 x 2.5 box room, looking outwards with random yaw and pitch;
each frame's depth map (518 x 388, VGGT's grid) is the exact ray-box distance, its confidence
random, its original image 1036 x 776 (``pred_from_orig`` = 0.5 scale) with a procedural
texture. The frames go through the export engine exactly as the stage streams them
(:func:`merg3r_flow.export.dense.iter_frames` -> :func:`build_dense` with a
:class:`VoxelAccumulator`), with the stage's defaults (top 50% confidence per frame, stride 1,
the automatic voxel edge, here from sampled box-surface points standing in for the BA points)
except the point budget: 1,000,000 by default, which this scene fills from the smallest N on,
so every N runs in the regime where the budget bounds memory (with the stage's 2,000,000 the
scene's ~1.9M voxels never reach it, and memory follows the number of occupied voxels up to
that plateau; ``--max-points 2000000`` shows it). Then the cloud is written as ``dense.ply``.
Depth maps are made on the fly, not read from Zarr: what is measured is lifting, colouring,
de-duplication and writing.

Recorded per N: wall time (frames and total), points lifted, points written, coarsenings,
the accumulator's peak rows, and the process's peak RSS (``ru_maxrss``) with its RSS before
streaming. Memory is flat in N when the peak RSS ratio to the smallest N stays near 1.
Writes benchmarks/results/bench_export.json.

Usage: ``python benchmarks/bench_export.py [--sizes 50 200 800] [--max-points 1000000]
[--voxel-size V (default automatic; a finer one makes the budget coarsen)] [--out JSON]``
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "bench_export.json"
DEPTH_W, DEPTH_H = 518, 388
ORIG_W, ORIG_H = 2 * DEPTH_W, 2 * DEPTH_H
BOX_LO, BOX_HI = np.array([-4.0, -3.0, 0.0]), np.array([4.0, 3.0, 2.5])
MIB = 2**20


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize()


def _cameras(n: int, seed: int = 0) -> Any:
    """N refined cameras on a circle of radius 1.5 at height 1.2, looking outwards."""
    from scipy.spatial.transform import Rotation

    from merg3r_flow.export.inputs import RefinedCameras

    rng = np.random.default_rng(seed)
    f = 0.9 * ORIG_W
    K = np.array([[f, 0, (ORIG_W - 1) / 2], [0, f, (ORIG_H - 1) / 2], [0, 0, 1.0]])
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        centre = np.array([1.5 * np.cos(a), 1.5 * np.sin(a), 1.2])
        yaw = a + rng.normal(scale=0.3)
        forward = np.array([np.cos(yaw), np.sin(yaw), rng.normal(scale=0.1)])
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])  # rows: camera axes in world (OpenCV)
        roll = Rotation.from_rotvec([0, 0, rng.normal(scale=0.05)]).as_matrix()
        R = roll @ R
        poses.append(np.concatenate([R, (-R @ centre)[:, None]], axis=1))
    return RefinedCameras(
        image_ids=np.arange(n, dtype=np.int64),
        cam_from_world=np.stack(poses),
        K=np.repeat(K[None], n, axis=0),
        k1=np.zeros(n),
        model=("PINHOLE",) * n,
        camera_id=np.zeros(n, np.int64),
        width=np.full(n, ORIG_W),
        height=np.full(n, ORIG_H),
        unregistered=0,
    )


def _depth_view(cameras: Any, row: int, rng: np.random.Generator) -> Any:
    """The exact z-depth of the box seen by camera ``row`` on the 518 x 388 grid."""
    from merg3r_flow.matching.verify import DepthView

    pred_from_orig = np.array([[0.5, 0.0, -0.25], [0.0, 0.5, -0.25]])  # pixel-centre exact
    vs, us = np.mgrid[0:DEPTH_H, 0:DEPTH_W]
    orig = (np.stack([us.ravel(), vs.ravel()], axis=1) + 0.25) / 0.5
    K = cameras.K[row]
    rays = np.concatenate([(orig - K[:2, 2]) / K[0, 0], np.ones((len(orig), 1))], axis=1)
    pose = cameras.cam_from_world[row]
    R, t = pose[:, :3], pose[:, 3]
    centre = -R.T @ t
    d = np.einsum("kj,nk->nj", R, rays).astype(np.float32)  # world rays, camera z = 1
    # from inside the box, each axis's exit distance is along the sign of the direction
    with np.errstate(divide="ignore"):
        exits = np.where(d > 0, BOX_HI - centre, BOX_LO - centre).astype(np.float32) / d
    depth = np.abs(exits).min(axis=1).reshape(DEPTH_H, DEPTH_W)
    confidence = rng.uniform(0.1, 1.0, size=depth.shape).astype(np.float32)
    return DepthView(depth.astype(np.float32), pred_from_orig, 1.0, confidence)


def _texture() -> np.ndarray:
    """A procedural original image (the same for every frame), [H, W, 3] uint8."""
    y, x = np.mgrid[0:ORIG_H, 0:ORIG_W]
    return np.stack([(x * 7) % 256, (y * 5) % 256, ((x // 32 + y // 32) % 2) * 255], axis=2).astype(
        np.uint8
    )


def child(n: int, max_points: int, voxel_size: float | None = None) -> dict[str, Any]:
    """Run one N in this process; return its measurements."""
    from merg3r_flow.export.dense import DenseOptions, build_dense, iter_frames, sample_spacing
    from merg3r_flow.export.voxel import VoxelAccumulator, auto_voxel_size
    from merg3r_flow.io.ply import write_ply

    cameras = _cameras(n)
    image = _texture()
    rng = np.random.default_rng(1)
    surface = rng.uniform(BOX_LO, BOX_HI, size=(5000, 3))
    axis = rng.integers(0, 3, size=5000)
    side = rng.integers(0, 2, size=5000)
    surface[np.arange(5000), axis] = np.where(side, BOX_HI[axis], BOX_LO[axis])
    row_of = {int(i): r for r, i in enumerate(cameras.image_ids)}

    def depth_of(image_id: int) -> Any:
        return _depth_view(cameras, row_of[image_id], np.random.default_rng(image_id))

    options = DenseOptions(max_points=max_points)
    spacing = sample_spacing(cameras, depth_of, options.stride)
    voxel = voxel_size or auto_voxel_size(surface, max_points, spacing)
    acc = VoxelAccumulator(voxel, max_points, origin=np.median(surface, axis=0))
    rss_before = _rss_bytes()
    t0 = time.perf_counter()
    result = build_dense(iter_frames(cameras, depth_of, lambda _i: image, options), acc)
    t_frames = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        cloud = result.cloud
        write_ply(
            Path(tmp) / "dense.ply",
            cloud.xyz.astype(np.float32),
            rgb=cloud.rgb,
            extra={"confidence": cloud.confidence},
        )
    total = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    inside = np.all((cloud.xyz > BOX_LO - 1e-3) & (cloud.xyz < BOX_HI + 1e-3), axis=1).mean()
    return {
        "n": n,
        "max_points": max_points,
        "points_lifted": result.points_in,
        "points_written": len(cloud),
        "start_voxel_m": round(float(voxel), 5),
        "final_voxel_m": round(float(cloud.voxel_size), 5),
        "coarsenings": result.coarsenings,
        "peak_accumulator_rows": result.peak_rows,
        "row_bound": max_points + acc.flush_points + DEPTH_W * DEPTH_H,
        "frames_s": round(t_frames, 2),
        "total_s": round(total, 2),
        "ms_per_frame": round(1000 * total / n, 1),
        "rss_before_mib": round(rss_before / MIB, 1),
        "peak_rss_mib": round(peak / MIB, 1),
        "fraction_on_box": round(float(inside), 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[50, 200, 800])
    parser.add_argument("--max-points", type=int, default=1_000_000)
    parser.add_argument("--voxel-size", type=float, default=None, help="default: automatic")
    parser.add_argument("--out", type=Path, default=RESULTS, help="results JSON")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.max_points, args.voxel_size)))
        return
    rows = []
    for n in args.sizes:
        argv = [sys.executable, __file__, "--child", str(n), "--max-points", str(args.max_points)]
        if args.voxel_size:
            argv += ["--voxel-size", str(args.voxel_size)]
        proc = subprocess.run(
            argv,
            capture_output=True,
            text=True,
            check=True,
        )
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(f"N={n} done in {rows[-1]['total_s']} s", file=sys.stderr)
    base = rows[0]["peak_rss_mib"]
    for r in rows:
        r["peak_rss_ratio"] = round(r["peak_rss_mib"] / base, 3)
    header = (
        f"{'N':>5} {'lifted':>11} {'written':>9} {'voxel m':>8} {'coarse':>6} "
        f"{'peak rows':>10} {'time s':>7} {'ms/frame':>8} {'RSS0 MiB':>9} {'peak MiB':>9} "
        f"{'ratio':>6}"
    )
    print(header)
    for r in rows:
        print(
            f"{r['n']:>5} {r['points_lifted']:>11,} {r['points_written']:>9,} "
            f"{r['final_voxel_m']:>8.4f} {r['coarsenings']:>6} {r['peak_accumulator_rows']:>10,} "
            f"{r['total_s']:>7.1f} "
            f"{r['ms_per_frame']:>8.1f} {r['rss_before_mib']:>9.1f} {r['peak_rss_mib']:>9.1f} "
            f"{r['peak_rss_ratio']:>6.3f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "benchmark": "bench_export",
        "depth_grid": f"{DEPTH_W}x{DEPTH_H}",
        "original": f"{ORIG_W}x{ORIG_H}",
        "max_points": args.max_points,
        "voxel_size": args.voxel_size or "automatic",
        "largest_peak_rss_ratio": max(r["peak_rss_ratio"] for r in rows),
        "rows": rows,
    }
    args.out.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
