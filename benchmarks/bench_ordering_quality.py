"""Ordering quality of the pseudo-video P* per descriptor backend, against ground-truth cameras.

For every scene (synthetic datasets of ``merg3r_flow.synth`` with exact trajectories, and the
``../shared/data`` scenes with reference cameras) and every backend, the embed engine
(``catalog_input`` + ``compute_descriptors``, as ``stages/embed.py``) and ``order_images`` with
default :class:`OrderOptions` are run, and measured:

- ``path_step``: mean ground-truth camera-centre distance between consecutive scene frames of
  the solved path (distractors and outliers left out of the sequence);
- ``true_step``: the same for the true video order (synthetic) or the image-name order
  (shared scenes whose names follow capture order; ``order_source`` says which, ``None`` when
  no such order is meaningful, e.g. the NeRF ``lego`` train views);
- ``random_step``: the mean over 20 random permutations of the scene frames;
- ``path_vs_true`` / ``random_vs_true`` (1.0 = as good as the capture order), ``path_vs_random``
  (the one ratio every scene has), ``path_med_vs_true`` (median step, robust to a few jumps);
- ``gap_pct``: 100 * (1 - path weight / provable upper bound) of the solved path;
- ``scene_flagged``: scene frames wrongly flagged as outliers;
- distractor runs: distractors flagged, and of the rest how many lie in the first / last 10 %
  of the path (``ceil(0.1 * len(path))`` positions each).

Usage: ``python benchmarks/bench_ordering_quality.py [--quick] [--backends a,b] [--out FILE]``.
A backend may carry options: ``--backends aliked-vlad,aliked-vlad@max_side=384+max_keypoints=512``.
``--quick`` (two small synthetic scenes and three small shared ones, histogram + tiny) takes
about two minutes on two cores; the full run (ALIKED on CPU dominates) takes 15-20 minutes.
Prints a table and writes JSON (default ``benchmarks/results/bench_ordering_quality.json``).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import re
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.catalog import CatalogOptions, catalog_input, resolve_record_path
from merg3r_flow.descriptors.driver import compute_descriptors
from merg3r_flow.descriptors.registry import BACKENDS, backend_options, create_backend
from merg3r_flow.errors import UserError
from merg3r_flow.features.store import FeatureStore, write_features
from merg3r_flow.io.reference import load_reference
from merg3r_flow.ordering.order import OrderOptions, order_images
from merg3r_flow.stages.embed import EmbedParams, feature_options
from merg3r_flow.synth import SynthOptions, generate

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
RESULTS = REPO / "benchmarks" / "results" / "bench_ordering_quality.json"
NAME_ORDERED_SHARED = frozenset({"fox", "temple_ring", "fountain_p11", "rgbd_5"})
"""Shared scenes whose (natural-sorted) image names follow the capture order."""
RANDOM_PERMUTATIONS = 20
END_FRACTION = 0.10
SYNTH_COMMON: dict[str, Any] = {
    "width": 320,
    "height": 240,
    "texture_size": 256,
    "cloud_points": 1000,
    "shuffle": True,
    "seed": 0,
}
SYNTH_FULL: dict[str, dict[str, Any]] = {
    "room_orbit_60": {"scene": "room", "trajectory": "orbit", "num_frames": 60},
    "house_walk_120": {"scene": "house", "trajectory": "walk", "num_frames": 120},
    "facade_walk_60": {"scene": "facade", "trajectory": "walk", "num_frames": 60},
    "turntable_orbit_60": {"scene": "turntable", "trajectory": "orbit", "num_frames": 60},
    "house_walk_100_d10": {
        "scene": "house",
        "trajectory": "walk",
        "num_frames": 100,
        "distractors": 10,
    },
}
SYNTH_QUICK: dict[str, dict[str, Any]] = {
    "room_orbit_60": SYNTH_FULL["room_orbit_60"],
    "house_walk_60_d6": {
        "scene": "house",
        "trajectory": "walk",
        "num_frames": 60,
        "distractors": 6,
    },
}
SHARED_QUICK = ("temple_ring", "fountain_p11", "rgbd_5")
BACKENDS_FULL = ("local-vlad", "aliked-vlad", "histogram", "tiny")
BACKENDS_QUICK = ("histogram", "tiny")


@dataclass(frozen=True)
class Scene:
    """One benchmark scene.

    Attributes:
        name: scene label.
        kind: ``"synthetic"`` or ``"shared"``.
        images: the image folder given to the embed engine.
        centers: ground-truth camera centre per scene-frame name.
        capture_order: scene-frame names in capture order, or None when unknown.
        order_source: ``"video"`` (synthetic truth), ``"names"`` (image-name order) or None.
        distractors: names of distractor frames (no camera).
        generate_s: seconds spent rendering the dataset (synthetic only).
    """

    name: str
    kind: str
    images: Path
    centers: dict[str, np.ndarray]
    capture_order: tuple[str, ...] | None
    order_source: str | None
    distractors: frozenset[str]
    generate_s: float = 0.0


def natural_key(name: str) -> list[Any]:
    """Sort key comparing digit runs as numbers (``r_2`` before ``r_10``)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _centers(reference_cameras: Any) -> dict[str, np.ndarray]:
    c = np.asarray(reference_cameras.centers(), np.float64)
    return {name: c[i] for i, name in enumerate(reference_cameras.names)}


def synthetic_scene(name: str, values: dict[str, Any], tmp: Path) -> Scene:
    """Render a synthetic dataset into ``tmp/name`` and read its ground truth."""
    options = SynthOptions(**{**SYNTH_COMMON, **values})
    out = tmp / name
    t0 = time.perf_counter()
    generate(options, out)
    seconds = time.perf_counter() - t0
    ref = load_reference(out)
    return Scene(
        name=name,
        kind="synthetic",
        images=out / "images",
        centers=_centers(ref.cameras),
        capture_order=ref.video_order,
        order_source="video",
        distractors=frozenset(ref.distractors),
        generate_s=seconds,
    )


def shared_scene(name: str) -> Scene | None:
    """A ``../shared/data`` scene, or None when it is absent."""
    root = SHARED / name
    if not (root / "gt").is_dir() or not (root / "images").is_dir():
        return None
    ref = load_reference(root)
    centers = _centers(ref.cameras)
    ordered = name in NAME_ORDERED_SHARED
    return Scene(
        name=name,
        kind="shared",
        images=root / "images",
        centers=centers,
        capture_order=tuple(sorted(centers, key=natural_key)) if ordered else None,
        order_source="names" if ordered else None,
        distractors=frozenset(),
    )


def mean_step(centers: dict[str, np.ndarray], names: Sequence[str]) -> float:
    """Mean camera-centre distance between consecutive names (NaN for fewer than two)."""
    if len(names) < 2:
        return float("nan")
    c = np.stack([centers[n] for n in names])
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).mean())


def median_step(centers: dict[str, np.ndarray], names: Sequence[str]) -> float:
    """Median camera-centre distance between consecutive names (NaN for fewer than two)."""
    if len(names) < 2:
        return float("nan")
    c = np.stack([centers[n] for n in names])
    return float(np.median(np.linalg.norm(np.diff(c, axis=0), axis=1)))


def random_step(centers: dict[str, np.ndarray], names: Sequence[str], seed: int = 0) -> float:
    """Mean over ``RANDOM_PERMUTATIONS`` seeded random orders of ``mean_step``."""
    rng = np.random.default_rng(seed)
    pool = list(names)
    vals = [
        mean_step(centers, [pool[i] for i in rng.permutation(len(pool))])
        for _ in range(RANDOM_PERMUTATIONS)
    ]
    return float(np.mean(vals))


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not np.isfinite(a) or not np.isfinite(b) or b <= 0:
        return None
    return a / b


def parse_backend_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``NAME`` or ``NAME@key=value+key=value`` (values parsed as YAML scalars) -> the backend
    name and its options, e.g. ``aliked-vlad@max_side=384``."""
    import yaml

    name, _, rest = spec.partition("@")
    opts: dict[str, Any] = {}
    for item in filter(None, rest.split("+")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--backends: {item!r} in {spec!r} is not key=value")
        opts[key] = yaml.safe_load(value)
    return name, opts


def embed(images: Path, backend_spec: str, device: str | None, tmp: Path) -> tuple[list[str], Any]:
    """The embed engine as ``stages/embed.py`` runs it: usable relpaths and descriptors."""
    scan = catalog_input(images, frames_dir=tmp / "frames", options=CatalogOptions(), fps=2.0)
    usable = scan.usable()
    backend_name, opts = parse_backend_spec(backend_spec)
    if device and backend_name == "aliked-vlad":
        opts["device"] = device
    paths = [resolve_record_path(scan.root, r) for r in usable]
    if BACKENDS[backend_name].from_local_features:
        # embed's one extraction: its default local features (features=, max_keypoints= and
        # resize_max_side= in the spec choose others), then the VLAD of the stored features
        local = {
            k: opts.pop(k) for k in ("features", "max_keypoints", "resize_max_side") if k in opts
        }
        params = EmbedParams(images=images, features=local.pop("features", "sift"), **local)
        store_path = tmp / f"features-{backend_spec}.zarr"
        write_features(
            store_path,
            [(r.image_id, p) for r, p in zip(usable, paths, strict=True)],
            feature_options(params, device),
        )
        backend = create_backend(backend_name, backend_options(backend_name, opts))
        store = FeatureStore(store_path)
        desc = np.zeros((len(paths), backend.dimension(store.attrs.descriptor_dim)), np.float32)
        backend.describe_store(store, desc)
        return [r.relpath for r in usable], desc
    backend = create_backend(backend_name, backend_options(backend_name, opts))
    desc = compute_descriptors(paths, backend, None)
    return [r.relpath for r in usable], desc


def evaluate(scene: Scene, backend_name: str, device: str | None, tmp: Path) -> dict[str, Any]:
    """Embed, order and score one scene with one backend."""
    t0 = time.perf_counter()
    names, desc = embed(scene.images, backend_name, device, tmp)
    embed_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = order_images(np.asarray(desc, np.float32), OrderOptions())
    order_s = time.perf_counter() - t0
    path_names = [names[i] for i in result.path]
    flagged = {names[i] for i in result.outliers}
    scene_path = [n for n in path_names if n in scene.centers]
    scene_frames = [n for n in names if n in scene.centers]
    true_ = mean_step(scene.centers, scene.capture_order) if scene.capture_order else None
    rand = random_step(scene.centers, scene_frames)
    path = mean_step(scene.centers, scene_path)
    row: dict[str, Any] = {
        "scene": scene.name,
        "kind": scene.kind,
        "backend": backend_name,
        "n_images": len(names),
        "n_scene": len(scene_frames),
        "n_path": len(path_names),
        "order_source": scene.order_source,
        "embed_s": round(embed_s, 2),
        "order_s": round(order_s, 3),
        "path_step": path,
        "true_step": true_,
        "random_step": rand,
        "path_vs_true": _ratio(path, true_),
        "random_vs_true": _ratio(rand, true_),
        "path_vs_random": _ratio(path, rand),
        "path_med_vs_true": _ratio(median_step(scene.centers, scene_path), true_),
        "path_weight": float(result.path_weight),
        "upper_bound": float(result.upper_bound),
        "gap_pct": 100.0 * result.gap,
        "exact": bool(result.exact),
        "outliers": len(flagged),
        "scene_flagged": len(flagged - scene.distractors),
    }
    if scene.distractors:
        m = len(path_names)
        end = math.ceil(END_FRACTION * m)
        pos = {n: i for i, n in enumerate(path_names)}
        kept = [pos[d] for d in scene.distractors if d in pos]
        at_start = sum(p < end for p in kept)
        at_end = sum(p >= m - end for p in kept)
        row.update(
            {
                "distractors": len(scene.distractors),
                "distractors_flagged": len(flagged & scene.distractors),
                "distractors_first10": at_start,
                "distractors_last10": at_end,
                "distractors_elsewhere": len(kept) - at_start - at_end,
                "distractor_positions": sorted(kept),
            }
        )
    return row


def _fmt(v: Any, spec: str = ".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec) if np.isfinite(v) else "nan"
    return str(v)


def print_table(rows: list[dict[str, Any]]) -> None:
    """Plain-text table of the rows (``*`` marks a name-order, not true-video, reference)."""
    head = (
        f"{'scene':20s} {'backend':12s} {'n':>4s} {'embed_s':>8s} {'path/true':>10s} "
        f"{'rand/true':>9s} {'path/rand':>9s} {'med/true':>8s} {'gap%':>6s} {'flagS':>5s} "
        f"{'distractors: flag/first/last/else':>34s}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        mark = "*" if r["order_source"] == "names" else " "
        d = ""
        if "distractors" in r:
            d = (
                f"{r['distractors_flagged']}/{r['distractors_first10']}/"
                f"{r['distractors_last10']}/{r['distractors_elsewhere']} of {r['distractors']}"
            )
        print(
            f"{r['scene'] + mark:20s} {r['backend']:12s} {r['n_images']:4d} {r['embed_s']:8.1f} "
            f"{_fmt(r['path_vs_true']):>10s} {_fmt(r['random_vs_true']):>9s} "
            f"{_fmt(r['path_vs_random'], '.3f'):>9s} {_fmt(r['path_med_vs_true']):>8s} "
            f"{r['gap_pct']:6.2f} {r['scene_flagged']:5d} {d:>34s}"
        )
    print("(* capture order = image-name order; '-' = no meaningful capture order)")


def summarise(rows: list[dict[str, Any]], backends: Sequence[str]) -> dict[str, Any]:
    """Per backend: geometric means of path/random and path/true, time, flagged scene frames."""
    out: dict[str, Any] = {}
    for b in backends:
        rs = [r for r in rows if r["backend"] == b]
        if not rs:
            continue
        pr = [r["path_vs_random"] for r in rs if r["path_vs_random"]]
        pt = [r["path_vs_true"] for r in rs if r["path_vs_true"]]
        syn = [r["path_vs_true"] for r in rs if r["kind"] == "synthetic" and r["path_vs_true"]]
        out[b] = {
            "scenes": len(rs),
            "geomean_path_vs_random": float(np.exp(np.mean(np.log(pr)))) if pr else None,
            "geomean_path_vs_true": float(np.exp(np.mean(np.log(pt)))) if pt else None,
            "geomean_path_vs_true_synthetic": float(np.exp(np.mean(np.log(syn)))) if syn else None,
            "embed_s_total": round(sum(r["embed_s"] for r in rs), 1),
            "images_total": sum(r["n_images"] for r in rs),
            "scene_flagged_total": sum(r["scene_flagged"] for r in rs),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the process exit status."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="few small scenes, histogram + tiny")
    ap.add_argument("--backends", default=None, help="comma-separated backend names")
    ap.add_argument("--device", default=None, help="torch device for aliked-vlad (default cpu)")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    if args.backends:
        backends: tuple[str, ...] = tuple(args.backends.split(","))
    else:
        backends = BACKENDS_QUICK if args.quick else BACKENDS_FULL
    synth_cases = SYNTH_QUICK if args.quick else SYNTH_FULL
    if args.quick:
        shared_names: tuple[str, ...] = SHARED_QUICK
    elif SHARED.is_dir():
        shared_names = tuple(sorted(p.name for p in SHARED.iterdir() if p.is_dir()))
    else:
        shared_names = ()
    rows: list[dict[str, Any]] = []
    scenes_meta: list[dict[str, Any]] = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_order_q_") as tmp_s:
        tmp = Path(tmp_s)
        scenes: list[Scene] = []
        for name, values in synth_cases.items():
            s = synthetic_scene(name, values, tmp)
            print(f"generated {name}: {len(s.centers)} frames in {s.generate_s:.1f} s", flush=True)
            scenes.append(s)
        for name in shared_names:
            s = shared_scene(name)
            if s is None:
                print(f"shared scene {name}: not found under {SHARED}, skipped")
            else:
                scenes.append(s)
        for s in scenes:
            scenes_meta.append(
                {
                    "scene": s.name,
                    "kind": s.kind,
                    "frames": len(s.centers),
                    "distractors": len(s.distractors),
                    "order_source": s.order_source,
                    "generate_s": round(s.generate_s, 1),
                    "options": {**SYNTH_COMMON, **synth_cases[s.name]}
                    if s.kind == "synthetic"
                    else None,
                }
            )
        for b in backends:
            for s in scenes:
                try:
                    row = evaluate(s, b, args.device, tmp)
                except UserError as exc:
                    print(f"backend {b} on {s.name}: skipped ({exc})", flush=True)
                    break
                rows.append(row)
                print(
                    f"{b:12s} {s.name:20s} n={row['n_images']:4d} "
                    f"path/rand={_fmt(row['path_vs_random'], '.3f')} "
                    f"path/true={_fmt(row['path_vs_true'])} embed={row['embed_s']:.1f}s",
                    flush=True,
                )
    print()
    print_table(rows)
    summary = summarise(rows, backends)
    print("\nper backend (geometric means over scenes):")
    print(f"{'backend':12s} {'path/rand':>9s} {'path/true':>9s} {'synth p/t':>9s} {'embed_s':>8s}")
    for b, s in summary.items():
        print(
            f"{b:12s} {_fmt(s['geomean_path_vs_random'], '.3f'):>9s} "
            f"{_fmt(s['geomean_path_vs_true']):>9s} "
            f"{_fmt(s['geomean_path_vs_true_synthetic']):>9s} {s['embed_s_total']:8.1f}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "mode": "quick" if args.quick else "full",
        "device": args.device or "cpu",
        "random_permutations": RANDOM_PERMUTATIONS,
        "end_fraction": END_FRACTION,
        "total_s": round(time.perf_counter() - start, 1),
    }
    doc = {"meta": meta, "scenes": scenes_meta, "rows": rows, "summary": summary}
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
