"""Scaling and accuracy of the ``match`` / ``track`` engine on synthetic orbits with exact GT.

Scenes: orbits of the synthetic room at 160 x 120 (rendered in memory, streamed: each image is
rendered, its features extracted and the image dropped). Subsets are windows of T = 100 frames
with overlap 5 along the true orbit order; the similarity graph is the exact top-20 by camera
pose. Per N it reports:

- ``pairs``, ``pairs_per_image``: pairs chosen by the per-subset k-NN rule (k = 5);
- ``extract_s``, ``pairs_s``, ``match_s``, ``verify_s``, ``track_s`` and ``ms_per_image`` (all
  but rendering; wall clock, noisy on a shared machine); ``cpu_ms_per_pair``: process CPU
  time of pairs + matching + verification + tracks per pair; ``peak_mib``: peak traced
  Python/numpy memory of the match + track part (features of all N images included);
- ``raw``, ``verified``: match counts; ``raw_prec``, ``ver_prec``: fraction of matches whose
  true reprojection error (GT depth and cameras) is under ``--gt-px``; ``tracks``,
  ``track_prec`` (all observations of the track within ``--gt-px`` of the GT reprojection of
  its first observation), ``conflicts``.

Verification uses *perturbed* geometry (depth x (1 + 1 % noise), camera rotation noise 0.1 deg)
and the precision experiment adds 30 % random wrong matches, so the verified precision is not
the ground truth itself. The neural sweep runs ALIKED + LightGlue on a few small N.

Usage: ``python benchmarks/bench_match.py [--quick] [--out FILE]``; prints a table and writes
JSON (default benchmarks/results/bench_match.json).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import tracemalloc
from pathlib import Path

import numpy as np

from merg3r_flow.features import FeatureOptions, make_extractor
from merg3r_flow.geometry.rotations import rotation_about_axis
from merg3r_flow.matching import DepthView, VerifyOptions, make_matcher, subset_knn_pairs
from merg3r_flow.matching.verify import lift, project, sample_depth, verify_matches
from merg3r_flow.ordering.similarity import TopKGraph
from merg3r_flow.synth.dataset import cached_scene
from merg3r_flow.synth.options import SynthOptions
from merg3r_flow.synth.render import render_view
from merg3r_flow.synth.trajectories import make_trajectory
from merg3r_flow.tracks import ObservedCameras, build_tracks, lift_observations, locate_tracks

REPO = Path(__file__).resolve().parents[1]
W, H = 160, 120
IDENT = np.array([[1.0, 0, 0], [0, 1.0, 0]])


def pose_graph(cams: np.ndarray, k: int = 20) -> TopKGraph:
    """Exact top-k graph of a pose similarity (camera distance + viewing-direction angle)."""
    C = -np.einsum("nji,nj->ni", cams[:, :, :3], cams[:, :, 3])
    d = cams[:, 2, :3]
    n = len(cams)
    k = min(k, n - 1)
    idx = np.zeros((n, k), np.int64)
    sc = np.zeros((n, k), np.float32)
    for s in range(0, n, 512):
        dist = np.linalg.norm(C[s : s + 512, None] - C[None], axis=2)
        dist += 2.0 * (1.0 - d[s : s + 512] @ d.T)
        dist[np.arange(dist.shape[0]), np.arange(s, s + dist.shape[0])] = np.inf
        part = np.argsort(dist, axis=1, kind="stable")[:, :k]
        idx[s : s + 512] = part
        sc[s : s + 512] = -np.take_along_axis(dist, part, 1)
    return TopKGraph(idx, sc)


def windows(n: int, size: int = 100, overlap: int = 5) -> list[np.ndarray]:
    step = size - overlap
    return [np.arange(s, min(s + size, n)) for s in range(0, max(n - overlap, 1), step)]


def perturb_cams(cams: np.ndarray, rng: np.random.Generator, deg: float) -> np.ndarray:
    """Rotate every camera by a random axis and an angle of ``deg`` degrees (std)."""
    out = cams.copy()
    for i in range(len(cams)):
        R = rotation_about_axis(rng.normal(size=3), float(np.radians(deg) * rng.normal()))
        out[i, :, :3] = R @ cams[i, :, :3]
        out[i, :, 3] = R @ cams[i, :, 3]
    return out


def true_err(xy0, xy1, depth0, cam0, cam1, K) -> np.ndarray:
    z = sample_depth(DepthView(depth0, IDENT), xy0)
    uv, zz = project(lift(xy0, z, cam0, K), cam1, K)
    e = np.linalg.norm(uv - xy1, axis=1)
    return np.where((z > 0) & (zz > 0) & np.isfinite(e), e, np.inf)


def run(n: int, features: str, max_kp: int, gt_px: float, outliers: float, seed: int = 0):
    scene = cached_scene("room", seed, 256)
    K = SynthOptions(width=W, height=H).intrinsics()
    cams = make_trajectory(scene, "orbit", n, np.random.default_rng(seed)).astype(np.float64)
    rng = np.random.default_rng(seed + 1)
    ex = make_extractor(FeatureOptions(name=features, max_keypoints=max_kp))
    feats, depth = [], np.zeros((n, H, W), np.float32)
    t_ext = 0.0
    for i in range(n):
        rgb, depth[i] = render_view(scene, cams[i], K, W, H)
        t0 = time.perf_counter()
        feats.append(ex.extract(rgb))
        t_ext += time.perf_counter() - t0
    noisy_depth = depth * (1.0 + 0.01 * rng.normal(size=depth.shape)).astype(np.float32)
    noisy_cams = perturb_cams(cams, rng, 0.1)
    matcher = make_matcher(features)

    tracemalloc.start()
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    pl = subset_knn_pairs(windows(n), graph=pose_graph(cams), k=5)
    t_pairs = time.perf_counter() - t0
    t_match = t_ver = 0.0
    raw = ver = raw_good = ver_good = 0
    edges: list[tuple[np.ndarray, ...]] = []
    for a, b in pl.pairs:
        t0 = time.perf_counter()
        m = matcher.match(feats[a], feats[b])
        t_match += time.perf_counter() - t0
        idx = m.indices
        if outliers > 0 and len(idx):
            nb = int(outliers * len(idx) / (1 - outliers))
            bad = np.stack(
                [rng.integers(0, len(feats[a]), nb), rng.integers(0, len(feats[b]), nb)], 1
            )
            idx = np.concatenate([idx, bad])
        scores = np.concatenate([m.scores, np.zeros(len(idx) - len(m), np.float32)])
        xy0, xy1 = feats[a].keypoints[idx[:, 0]], feats[b].keypoints[idx[:, 1]]
        t0 = time.perf_counter()
        z0 = sample_depth(DepthView(noisy_depth[a], IDENT), xy0)
        z1 = sample_depth(DepthView(noisy_depth[b], IDENT), xy1)
        v = verify_matches(
            xy0,
            xy1,
            noisy_cams[a],
            K,
            noisy_cams[b],
            K,
            z0,
            z1,
            VerifyOptions(threshold_px=gt_px),
        )
        t_ver += time.perf_counter() - t0
        good = true_err(xy0, xy1, depth[a], cams[a], cams[b], K) < gt_px
        raw += v.raw
        ver += v.verified
        raw_good += int(good.sum())
        ver_good += int((good & v.mask).sum())
        k = idx[v.mask]
        edges.append((np.full(len(k), a), k[:, 0], np.full(len(k), b), k[:, 1], scores[v.mask]))
    t0 = time.perf_counter()
    cat = [np.concatenate([e[j] for e in edges]) for j in range(5)]
    tg = build_tracks(*cat)
    xy = np.zeros((len(tg.image), 2), np.float32)
    for i in np.unique(tg.image):
        sel = tg.image == i
        xy[sel] = feats[i].keypoints[tg.keypoint[sel]]
    z = np.zeros(len(xy))
    for i in np.unique(tg.image):
        sel = tg.image == i
        z[sel] = sample_depth(DepthView(noisy_depth[i], IDENT), xy[sel])
    Ks = np.broadcast_to(K, (len(xy), 3, 3))
    cameras = ObservedCameras(tg.image, noisy_cams, np.repeat(K[None], len(noisy_cams), 0))
    pts = locate_tracks(tg.track, tg.num_tracks, xy, cameras, z, np.ones(len(z)))
    t_track = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    # track precision: every observation within gt_px of the GT reprojection of the first one
    _, first = np.unique(tg.track, return_index=True)
    z_true = np.zeros(len(xy))
    for i in np.unique(tg.image):
        sel = tg.image == i
        z_true[sel] = sample_depth(DepthView(depth[i], IDENT), xy[sel])
    f = first[tg.track]
    X = lift_observations(xy[f], z_true[f], cams[tg.image[f]], Ks)
    x_cam = np.einsum("oij,oj->oi", cams[tg.image][:, :, :3], X) + cams[tg.image][:, :, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        uv = (x_cam @ K.T)[:, :2] / x_cam[:, 2:3]
    err = np.linalg.norm(uv - xy, axis=1)
    bad_obs = ~((err < gt_px) & (x_cam[:, 2] > 0))
    bad_track = np.bincount(tg.track, weights=bad_obs, minlength=tg.num_tracks) > 0
    located = int(pts.valid.sum())
    return {
        "features": features,
        "n": n,
        "pairs": len(pl),
        "pairs_per_image": round(len(pl) / n, 3),
        "extract_s": round(t_ext, 2),
        "pairs_s": round(t_pairs, 3),
        "match_s": round(t_match, 2),
        "verify_s": round(t_ver, 2),
        "track_s": round(t_track, 2),
        "ms_per_image": round(1000 * (t_ext + t_pairs + t_match + t_ver + t_track) / n, 2),
        "cpu_ms_per_pair": round(1000 * cpu / max(len(pl), 1), 2),
        "peak_mib": round(peak / 2**20, 1),
        "outliers": outliers,
        "raw": raw,
        "verified": ver,
        "raw_prec": round(raw_good / max(raw, 1), 4),
        "ver_prec": round(ver_good / max(ver, 1), 4),
        "recall": round(ver_good / max(raw_good, 1), 4),
        "tracks": tg.num_tracks,
        "track_prec": round(1.0 - float(bad_track.mean()) if tg.num_tracks else 0.0, 4),
        "located": located,
        "conflicts": tg.conflicting,
    }


def union_find_scaling(edges: int, images: int = 2000, seed: int = 0) -> dict[str, float]:
    """Time and peak memory of ``build_tracks`` on random matches between nearby images."""
    rng = np.random.default_rng(seed)
    i0 = rng.integers(0, images, edges)
    i1 = (i0 + rng.integers(1, 6, edges)) % images
    k0 = rng.integers(0, 4096, edges)
    k1 = rng.integers(0, 4096, edges)
    w = rng.random(edges)
    tracemalloc.start()
    t0 = time.perf_counter()
    tg = build_tracks(i0, k0, i1, k1, w)
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {
        "edges": edges,
        "seconds": round(dt, 2),
        "peak_mib": round(peak / 2**20, 1),
        "tracks": tg.num_tracks,
        "conflicting": tg.conflicting,
        "removed_edges": tg.removed_edges,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sweeps (< 5 minutes)")
    ap.add_argument("--gt-px", type=float, default=4.0, help="precision threshold (pixels)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks/results/bench_match.json")
    ap.add_argument("--sizes", type=int, nargs="*", help="SIFT sweep sizes (default by mode)")
    ap.add_argument("--neural-sizes", type=int, nargs="*", help="ALIKED sweep sizes")
    ap.add_argument(
        "--no-extras", action="store_true", help="skip the wrong-match and union-find runs"
    )
    args = ap.parse_args()
    sift_ns = (
        args.sizes
        if args.sizes is not None
        else ((200, 500, 1000) if args.quick else (200, 500, 1000, 2000, 5000))
    )
    neural_ns = (
        args.neural_sizes
        if args.neural_sizes is not None
        else ((10, 20) if args.quick else (20, 40, 80))
    )
    rows = []
    for n in sift_ns:
        rows.append(run(n, "sift", 1024, args.gt_px, 0.0))
        print("row", rows[-1], flush=True)
    if not args.no_extras:
        rows.append(run(200, "sift", 1024, args.gt_px, 0.3))
    for n in neural_ns:
        rows.append(run(n, "aliked", 512, args.gt_px, 0.0))
        print("row", rows[-1], flush=True)
    extras = () if args.no_extras else ((10**6,) if args.quick else (10**6, 4 * 10**6))
    uf = [union_find_scaling(e) for e in extras]
    for r in uf:
        print("union-find", r)
    keys = list(rows[0])
    print(" ".join(f"{k:>10s}" for k in keys))
    for r in rows:
        print(" ".join(f"{r[k]!s:>10s}" for k in keys))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "platform": platform.platform(),
        "quick": args.quick,
        "image_size": [W, H],
        "gt_px": args.gt_px,
        "k": 5,
        "subset_size": 100,
        "overlap": 5,
    }
    args.out.write_text(json.dumps({"meta": meta, "rows": rows, "union_find": uf}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
