"""Benchmark of ``merg3r synth``: frames/s at 320x240 per scene and the time for 1,000 frames.

Usage: ``python benchmarks/bench_synth.py [--frames 30] [--full [--full-scene house]]``. Each
scene is generated end to end with ``generate`` (rendering, depth, PNG, visibility of the
reference cloud); the scene build (texture synthesis) is timed separately. ``--full`` also
generates a real 1,000-frame dataset of one scene (default house/walk, the slowest) from a cold
scene cache and records its measured wall time; otherwise the 1,000-frame time is only projected
from the measured rate. Writes benchmarks/results/bench_synth.json.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from merg3r_flow.synth import SynthOptions, generate
from merg3r_flow.synth.dataset import cached_scene


def bench_scene(scene: str, frames: int, root: Path) -> dict[str, float | str | int]:
    """Time one dataset of ``frames`` frames at 320x240 (scene build excluded from the rate)."""
    t0 = time.perf_counter()
    cached_scene(scene, 0, 512)
    build = time.perf_counter() - t0
    opts = SynthOptions(scene=scene, num_frames=frames, width=320, height=240)
    t1 = time.perf_counter()
    generate(opts, root / scene)
    seconds = time.perf_counter() - t1
    fps = frames / seconds
    return {
        "scene": scene,
        "trajectory": opts.resolved_trajectory(),
        "frames": frames,
        "build_s": round(build, 2),
        "render_write_s": round(seconds, 2),
        "frames_per_s": round(fps, 2),
        "projected_1000_frames_s": round(build + 1000 / fps, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--full", action="store_true", help="also render 1,000 frames of a scene")
    parser.add_argument("--full-scene", default="house", help="scene of the 1,000-frame run")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for scene in ("room", "turntable", "house", "facade"):
            rows.append(bench_scene(scene, args.frames, Path(tmp)))
        full = None
        if args.full:
            cached_scene.cache_clear()  # the measured run includes the scene build
            opts = SynthOptions(scene=args.full_scene, num_frames=1000, width=320, height=240)
            t0 = time.perf_counter()
            cached_scene(opts.scene, opts.seed, opts.texture_size)
            t1 = time.perf_counter()
            summary = generate(opts, Path(tmp) / "full")
            t2 = time.perf_counter()
            full = {
                "scene": opts.scene,
                "trajectory": opts.resolved_trajectory(),
                "frames": opts.num_frames,
                "build_s": round(t1 - t0, 1),
                "render_write_s": round(t2 - t1, 1),
                "wall_s": round(t2 - t0, 1),
                "frames_per_s": round(opts.num_frames / (t2 - t1), 2),
                "cloud_points": summary.cloud_points,
            }
    header = list(rows[0])
    print(" | ".join(f"{h:>22}" for h in header))
    for r in rows:
        print(" | ".join(f"{r[h]!s:>22}" for h in header))
    if full is not None:
        print(
            f"measured 1,000 {full['scene']}/{full['trajectory']} frames at 320x240: "
            f"{full['wall_s']} s wall ({full['build_s']} s build), {full['frames_per_s']} frames/s"
        )
    out = Path(__file__).resolve().parent / "results" / "bench_synth.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "synth",
        "resolution": [320, 240],
        "cpu_count": os.cpu_count(),
        "rows": rows,
        "measured_1000_frames": full,
    }
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
