"""Dense depth of the classical backend: plane-sweep stereo against the sparse baseline.

Per scene, two runs of the whole pipeline, both through the CLI:

- ``sparse``: ``merg3r run IMAGES -w W/sparse --accept-partial`` (the defaults: the ``colmap``
  backend's depth is its triangulated points);
- ``dense``: a copy of that workspace with ``infer-subset.backend_options.dense.enabled: true``
  in its ``merg3r.yaml``, run again: staleness reruns ``infer-subset`` and everything after it
  (the seconds in the table are those stages', from their manifests).

A spec ``SCENE@T`` sets ``partition.subset_size = T`` in both (several subsets, so that
``align`` works across them). Scenes: a folder of ``../shared/data`` or
``synth:SCENE[/TRAJECTORY]:N:WxH`` (as in ``bench_peers.py``).

Measured per run:

- depth against the reference depth (synthetic scenes: ``gt/depth.zarr``; ``rgbd_5``: its
  RGB-D depth): each subset's depth maps are scaled by one factor per subset (the median of
  reference / predicted over all its pixels), then per pixel the relative error; ``density`` is
  the share of prediction pixels (inside the image) with a depth, ``rel`` the median relative
  error, ``<1%`` / ``<5%`` the shares within those errors;
- ``align``: which transform each subset pair chose (``dense``: from the shared frames' depth
  points, ``cameras``: from the shared cameras, ``hybrid``: both; see the align stage), the
  depth correspondences it had, and the ATE / AUC@30 of the aligned cameras before bundle
  adjustment;
- the final cameras (AUC@30, ATE) and the exported dense cloud (points, accuracy and
  completion against ``gt/points.ply`` where the scene has one);
- seconds: ``infer-subset`` (the stereo is inside it) and the stages it reruns.

Rows print as they finish; ``--resume`` skips (scene, variant) rows already in ``--out``.

    python benchmarks/bench_dense.py --scenes "synth:room:40:640x480@15" lego_synthetic@30 \
        rgbd_5 --keep /tmp/bench_dense --out benchmarks/results/bench_dense.json --resume
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common
from bench_peers import prepare_scene, read_stage_manifests, run_measured, split_spec

DENSE_STAGES = ("infer-subset", "align", "match", "track", "bundle-adjust", "export")


def reference_depth(data: Path) -> dict[str, np.ndarray] | None:
    """Image name -> [H, W] float32 reference z-depth (0: none), or None without one."""
    if (data / "gt" / "depth.zarr").is_dir():
        import zarr

        group = zarr.open_group(str(data / "gt" / "depth.zarr"), mode="r")
        names = list(group.attrs["image_names"])
        return {name: np.asarray(group["depth"][i]) for i, name in enumerate(names)}
    folder = data / "gt" / "depth"
    if folder.is_dir():  # RGB-D: 16-bit millimetres, named like the images
        import cv2

        out = {}
        for image in sorted((data / "images").iterdir()):
            pgm = folder / f"{image.stem}.pgm"
            if pgm.is_file():
                raw = cv2.imread(str(pgm), cv2.IMREAD_UNCHANGED)
                out[image.name] = raw.astype(np.float32) / 1000.0
        return out
    return None


def catalogue_names(ws: Path) -> dict[int, str]:
    """Catalogue image id -> its relative path."""
    import pyarrow.parquet as pq

    table = pq.read_table(ws / "embed" / "catalog.parquet").to_pydict()
    return dict(zip(table["image_id"], table["relpath"], strict=True))


def depth_errors(ws: Path, truth: dict[str, np.ndarray]) -> dict[str, Any]:
    """Density and relative error of every subset's depth maps (see the module docstring)."""
    import zarr

    names = catalogue_names(ws)
    rels: list[np.ndarray] = []
    density: list[float] = []
    for unit in sorted((ws / "infer-subset").glob("subset_*")):
        group = zarr.open_group(str(unit / "prediction.zarr"), mode="r")
        ids = np.asarray(group["image_ids"])
        reg = np.asarray(group["registered"])
        depth = np.asarray(group["depth"])
        A = np.asarray(group["pred_from_orig"])
        pairs: list[tuple[np.ndarray, np.ndarray]] = []
        for k in np.flatnonzero(reg):
            ref = truth.get(Path(names[int(ids[k])]).name)
            if ref is None:
                continue
            hh, ww = ref.shape
            rows, cols = np.mgrid[0 : depth.shape[1], 0 : depth.shape[2]]
            lin = np.linalg.inv(A[k][:, :2])
            pred_px = np.stack([cols.ravel(), rows.ravel()], 1).astype(np.float64) - A[k][:, 2]
            orig = pred_px @ lin.T
            c = np.floor(orig[:, 0] + 0.5).astype(int)
            r = np.floor(orig[:, 1] + 0.5).astype(int)
            inside = (c >= 0) & (c < ww) & (r >= 0) & (r < hh)
            d = depth[k].ravel()[inside]
            g = ref[r[inside], c[inside]]
            density.append(float(np.mean(d > 0)))
            ok = (d > 0) & (g > 0)
            pairs.append((d[ok], g[ok]))
        if not pairs:
            continue
        d = np.concatenate([p[0] for p in pairs])
        g = np.concatenate([p[1] for p in pairs])
        if len(d) == 0:
            continue
        scale = float(np.median(g / d))
        rels.append(np.abs(d * scale - g) / g)
    if not rels:
        return {"density": float(np.mean(density)) if density else 0.0}
    rel = np.concatenate(rels)
    return {
        "density": round(float(np.mean(density)), 4),
        "depth_pixels": len(rel),
        "rel_median": round(float(np.median(rel)), 5),
        "within_1pct": round(float(np.mean(rel < 0.01)), 4),
        "within_5pct": round(float(np.mean(rel < 0.05)), 4),
    }


def align_facts(ws: Path, data: Path) -> dict[str, Any]:
    """Pair methods of ``align`` and the accuracy of the aligned cameras (before BA)."""
    import pyarrow.parquet as pq

    from merg3r_flow.eval.evaluate import evaluate
    from merg3r_flow.io.reference import load_reference
    from merg3r_flow.results import aligned_cameras

    pairs = pq.read_table(ws / "align" / "pairs.parquet").to_pydict()
    methods = pairs.get("method", [])
    result = evaluate(load_reference(data), aligned_cameras(ws))
    traj = result.cameras.trajectory
    counts = {m: methods.count(m) for m in sorted(set(methods))}
    return {
        "align_methods": " ".join(f"{m}:{c}" for m, c in counts.items()) or "-",
        "align_correspondences": int(sum(pairs.get("correspondences", []))),
        "aligned_auc30": round(result.cameras.auc["AUC@30"], 2),
        "aligned_ate": None if traj is None else traj.ate,
    }


def final_facts(ws: Path, data: Path) -> dict[str, Any]:
    """Final cameras and dense cloud, by ``merg3r eval``."""
    cmd = [*common.merg3r(), "eval", str(ws), "-r", str(data)]
    dense = ws / "export" / "dense.ply"
    if dense.is_file() and (data / "gt" / "points.ply").is_file():
        cmd += ["--points", str(dense)]
    run_measured(cmd, ws / "eval.log")
    m = json.loads((ws / "eval" / "metrics.json").read_text())
    pts = m.get("points") or {}
    traj = m["cameras"].get("trajectory") or {}
    from merg3r_flow.io.ply import read_ply

    return {
        "registered": m["num_registered"],
        "images": m["num_reference_images"],
        "auc30": round(m["cameras"]["auc"]["AUC@30"], 2),
        "ate": traj.get("ate"),
        "dense_points": len(read_ply(dense)["xyz"]) if dense.is_file() else 0,
        "accuracy": pts.get("accuracy_mean"),
        "completion": pts.get("completion_mean"),
    }


def run_variant(spec: str, variant: str, root: Path) -> dict[str, Any]:
    """One (scene, variant) row."""
    scene, size = split_spec(spec)
    label, data, n = prepare_scene(scene, root)
    tag = spec.replace("/", "_").replace(":", "_").replace("@", "_T")
    ws = root / tag / variant
    settings: dict[str, Any] = {"partition": {"subset_size": size}} if size else {}
    if variant == "dense":
        sparse = root / tag / "sparse"
        if not (sparse / "export" / "manifest.json").is_file():
            raise SystemExit(f"{spec}: run the sparse variant first")
        if ws.exists():
            shutil.rmtree(ws)
        shutil.copytree(sparse, ws, symlinks=True)
        for stale in ("eval",):
            shutil.rmtree(ws / stale, ignore_errors=True)
        settings.setdefault("infer-subset", {})["backend_options"] = {"dense": {"enabled": True}}
    ws.mkdir(parents=True, exist_ok=True)
    (ws / "merg3r.yaml").write_text(json.dumps(settings, indent=1) + "\n")
    cmd = [*common.merg3r(), "run", str(data / "images"), "-w", str(ws), "--accept-partial"]
    start = time.perf_counter()
    run_measured(cmd, ws.parent / f"{variant}.run.log")
    wall = time.perf_counter() - start
    stages = read_stage_manifests(ws)
    row: dict[str, Any] = {
        "scene": label + (f" T={size}" if size else ""),
        "spec": spec,
        "variant": variant,
        "images": n,
        "infer_s": stages.get("infer-subset", {}).get("s"),
        "rerun_stages_s": round(sum(stages.get(s, {}).get("s", 0.0) for s in DENSE_STAGES), 1),
        "wall_s": round(wall, 1),
        "stages": stages,
    }
    truth = reference_depth(data)
    if truth:
        row.update(depth_errors(ws, truth))
    row.update(align_facts(ws, data))
    row.update(final_facts(ws, data))
    return row


COLUMNS = (
    "scene", "variant", "density", "rel_median", "within_5pct", "align_methods",
    "align_correspondences",
    "aligned_ate", "auc30", "ate", "dense_points", "accuracy", "completion", "infer_s",
    "rerun_stages_s",
)  # fmt: skip


def fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", required=True)
    parser.add_argument("--keep", type=Path, required=True, help="workspaces and datasets")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args()
    rows: list[dict[str, Any]] = []
    if args.resume and args.out.is_file():
        rows = json.loads(args.out.read_text()).get("rows", [])
    done = {(r["spec"], r["variant"]) for r in rows}
    print("| " + " | ".join(COLUMNS) + " |", flush=True)
    print("|" + "---|" * len(COLUMNS), flush=True)
    for r in rows:
        print("| " + " | ".join(fmt(r.get(c)) for c in COLUMNS) + " |", flush=True)
    for spec in args.scenes:
        for variant in ("sparse", "dense"):
            if (spec, variant) in done:
                continue
            row = run_variant(spec, variant, args.keep)
            rows.append(row)
            print("| " + " | ".join(fmt(row.get(c)) for c in COLUMNS) + " |", flush=True)
            common.write_results(args.out, args, rows=rows)


if __name__ == "__main__":
    main()
