"""Timings of the align engine: correspondences of two 100-frame subsets sharing 5 frames at
518 x 392, one dense IRLS fit, and the pose graph of 100 subsets. Prints a table and writes
benchmarks/results/bench_align.json. Run from the repository root with ``PYTHONPATH=.`` (it reuses
the test scenes of tests/align)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from merg3r_flow.align import (
    PoseGraphOptions,
    align_correspondences,
    chain,
    optimise_pose_graph,
    shared_correspondences,
    spanning_tree,
)
from merg3r_flow.align.views import SubsetView
from merg3r_flow.geometry.rotations import rotation_about_axis
from tests.align.scene import intrinsics, make_view, orbit_cameras, random_sim3
from tests.align.test_graph import _edge, _truth


def _big_view(subset_id: int, ids: np.ndarray, cams: np.ndarray, rng) -> SubsetView:
    small = make_view(subset_id, ids[:5], cams[:5], intrinsics(1036, 784, 800.0), (1036, 784),
                      0.5, random_sim3(rng))  # fmt: skip
    t = len(ids)
    pad = t - 5
    depth = np.concatenate([small.depth, np.repeat(small.depth[:1], pad, 0)])
    conf = np.concatenate([small.confidence, np.repeat(small.confidence[:1], pad, 0)])
    rep = lambda x: np.concatenate([x, np.repeat(x[:1], pad, 0)])  # noqa: E731
    return SubsetView(
        subset_id, ids, rep(small.cam_from_world), rep(small.K), rep(small.pred_from_orig),
        rep(small.original_size), depth, conf, np.ones(t, bool), rep(small.K_original),
    )  # fmt: skip


def main() -> None:
    rng = np.random.default_rng(0)
    cams = orbit_cameras(5, rng)
    a = _big_view(0, np.r_[np.arange(5), np.arange(100, 195)], cams, rng)
    b = _big_view(1, np.r_[np.arange(5), np.arange(200, 295)], cams, rng)
    t0 = time.perf_counter()
    corr = shared_correspondences(a, b)
    t_cold = time.perf_counter() - t0  # includes importing scipy.stats
    t0 = time.perf_counter()
    corr = shared_correspondences(a, b)
    t_corr = time.perf_counter() - t0
    t0 = time.perf_counter()
    pair = align_correspondences(corr)
    t_fit = time.perf_counter() - t0
    truth = _truth(100, 1)
    edges = []
    for k in range(100):
        for d in (1, 2, 3):
            if k + d < 100:
                noise = (
                    float(np.exp(rng.normal(scale=0.001))),
                    rotation_about_axis(rng.normal(size=3), np.radians(0.05)),
                    rng.normal(scale=0.001, size=3),
                )
                edges.append(_edge(truth, k, k + d, noise=noise))
    init = chain(0, spanning_tree(0, edges))
    t0 = time.perf_counter()
    sol = optimise_pose_graph(0, edges, init, PoseGraphOptions())
    t_pg = time.perf_counter() - t0
    rows = {
        "correspondences_cold_s (first call, imports scipy.stats)": t_cold,
        "correspondences_s (2 x 100 frames, 5 shared, 518x392)": t_corr,
        "irls_fit_s": t_fit,
        "pose_graph_100_subsets_297_edges_s": t_pg,
    }
    info = {"n_points": corr.n_points, "irls_iterations": pair.fit.iterations if pair.fit else 0,
            "pose_graph_iterations": sol.outer_iterations}  # fmt: skip
    for k, v in rows.items():
        print(f"{k:60s} {v:8.3f}")
    print(info)
    out = Path(__file__).parent / "results" / "bench_align.json"
    out.write_text(json.dumps({"timings": rows, "info": info}, indent=2))


if __name__ == "__main__":
    main()
