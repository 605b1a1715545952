"""End to end `align` on synthetic house walk-throughs with the `simulated` backend.

synth -> embed (histogram) -> order -> partition -> infer-subset (simulated, noise levels) ->
align -> eval. Align variants: ``pose_graph`` (the default: per pair the better of the dense
fit and the shared cameras on held-out shared cameras, robust pose graph), ``chain`` (same
pairs, naive breadth-first chaining), ``dense-only`` (the dense fit whenever trusted) and
``cameras-only`` (the shared cameras' transform). Partitions: ``interleave`` without anchors
(a chain of subsets), ``anchors`` (interleave with ``--anchors`` frames in every subset, the
default: every two subsets share them, a complete graph), ``sliding`` with an overlap above
half a window (subset s shares frames with s + 1 and s + 2: a graph with cycles) and
``contiguous`` (sliding with the small overlap ``--overlap``, the layout of the classical
backend: a chain of subsets, closed only by ``align.links``; align variant ``no-links`` is the
same without them) and ``strided`` (``partition --stride``: the same windows over each of
``--stride`` strided passes; passes over one place share frames only where they turn, links
join them). Reports,
per configuration, the ATE of the aligned cameras
(Sim(3)-aligned to the truth, truth units; ``ATE*`` excludes the frames the backend made
catastrophically wrong) against the injected translation noise ``sigma_t`` (RMS camera-centre
error per frame), the RRE (deg) and AUC@30 of `merg3r eval`, the pair methods, the frames the
pair checks rejected, and the align time. Prints a table and writes
benchmarks/results/bench_align_e2e.json.

    .venv/bin/python benchmarks/bench_align_e2e.py [--sizes 200 2000] [--width 160 --height 120]
        [--configs interleave:mild anchors:mild ... sliding:mild] [--aligns pose_graph chain]
        [--out F --merge]

With ``--merge`` the rows already in ``--out`` are kept and their configurations are not run
again (a stopped run resumes); ``--out`` is rewritten after every row.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from common import write_results

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.geometry.sim3 import umeyama
from merg3r_flow.io.reference import load_reference
from merg3r_flow.schemas.artifacts import (
    AlignedCameraRow,
    AlignedPairRow,
    CatalogRow,
    SubsetPredictionGroup,
)
from merg3r_flow.store import open_zarr, read_table

NOISE = {
    "mild": {},  # backend defaults: 1 deg, 0.01 scene scales, depth 2% smooth + 1% per pixel
    "medium": {
        "rotation_noise_deg": 2.0,
        "translation_noise": 0.02,
        "depth_noise_lowfreq": 0.04,
        "depth_noise_pixel": 0.02,
    },
    "outliers": {"outlier_rate": 0.1, "confidence_floor": 1.0},  # hidden from the confidence
}
ALIGN = {
    "pose_graph": ([], {}),
    "chain": (["--solver", "chain"], {}),
    "dense-only": ([], {"pair": {"evidence": "dense"}}),
    "cameras-only": ([], {"pair": {"evidence": "cameras"}}),
    "no-links": ([], {"links": {"enabled": False}}),
}
CONFIGS = [
    "interleave:mild", "interleave:medium", "interleave:outliers", "anchors:mild",
    "anchors:medium", "anchors:outliers", "sliding:mild", "contiguous:mild",
]  # fmt: skip


def cli(*argv: object) -> None:
    rc = run_cli(build_app(), [str(a) for a in argv])
    if rc != 0:
        raise SystemExit(f"command failed ({rc}): {argv}")


def ate(w: Path, data: Path, exclude: set[int]) -> float:
    cams = read_table(w / "align" / "cameras.parquet", AlignedCameraRow).to_pylist()
    names = {
        r["image_id"]: r["relpath"]
        for r in read_table(w / "embed" / "catalog.parquet", CatalogRow).to_pylist()
    }
    ref = load_reference(data).cameras
    index = ref.index()
    pred, true = [], []
    for r in cams:
        if r["registered"] and r["image_id"] not in exclude:
            P = np.array(r["cam_from_world"]).reshape(3, 4)
            T = ref.cam_from_world[index[names[r["image_id"]]]]
            pred.append(-P[:, :3].T @ P[:, 3])
            true.append(-T[:, :3].T @ T[:, 3])
    p, t = np.array(pred), np.array(true)
    s, R, tr = umeyama(p, t)
    return float(np.sqrt(np.mean(np.sum((s * p @ R.T + tr - t) ** 2, axis=1))))


def infos(w: Path) -> list[dict]:
    out = []
    for unit in sorted((w / "infer-subset").glob("subset_*")):
        _, attrs = open_zarr(unit / "prediction.zarr", SubsetPredictionGroup)
        out.append(dict(attrs.info))
    return out


def _key(r: dict) -> tuple:
    return (r["frames"], r["partition"], r["noise"], r["align"])


def _write(
    out: Path, args: argparse.Namespace, runs: list[dict], kept: list[dict], rows: list[dict]
) -> None:
    """``out`` (atomically) with ``kept``'s rows, each replaced by the row of ``rows`` that
    measured its configuration again, then the new ones."""
    new = {_key(r) for r in rows}
    write_results(out, args, runs=runs, rows=[r for r in kept if _key(r) not in new] + rows)


def _partitions(args: argparse.Namespace) -> dict[str, tuple[str, list[object]]]:
    t, o = args.subset_size, args.overlap
    return {
        "interleave": (f"interleave T={t} O={o} (chain)",
                       ["--strategy", "interleave", "--anchors", 0, "--subset-size", t,
                        "--overlap", o]),
        "anchors": (f"interleave T={t} O={o} A={args.anchors}",
                    ["--strategy", "interleave", "--anchors", args.anchors, "--subset-size", t,
                     "--overlap", o]),
        "sliding": (f"sliding T={t} O={args.sliding_overlap}",
                    ["--strategy", "sliding", "--subset-size", t, "--overlap",
                     args.sliding_overlap]),
        "contiguous": (f"sliding T={t} O={o} (chain)",
                       ["--strategy", "sliding", "--subset-size", t, "--overlap", o]),
        "strided": (f"sliding T={t} O={o} stride={args.stride}",
                    ["--strategy", "sliding", "--subset-size", t, "--overlap", o,
                     "--stride", args.stride]),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--subset-size", type=int, default=40)
    ap.add_argument("--overlap", type=int, default=5)
    ap.add_argument("--sliding-overlap", type=int, default=30)
    ap.add_argument("--anchors", type=int, default=4, help="A of the 'anchors' partition")
    ap.add_argument("--stride", type=int, default=2, help="passes of the 'strided' partition")
    ap.add_argument("--configs", nargs="+", default=CONFIGS, help="partition:noise")
    ap.add_argument("--aligns", nargs="+", default=list(ALIGN))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_align_e2e.json"))
    ap.add_argument(
        "--merge",
        action="store_true",
        help="keep --out's rows and skip the configurations they already hold (resume)",
    )
    args = ap.parse_args()
    partitions = _partitions(args)
    for c in args.configs:
        part, _, noise = c.partition(":")
        if part not in partitions or noise not in NOISE:
            raise SystemExit(
                f"--configs {c}: expected PARTITION:NOISE with PARTITION in "
                f"{sorted(partitions)} and NOISE in {sorted(NOISE)}"
            )
    kept: list[dict] = []
    runs = [{k: str(v) for k, v in vars(args).items()}]
    if args.merge and args.out.exists():
        old = json.loads(args.out.read_text())
        kept = old.get("rows", [])
        runs = old.get("runs", [old.get("args", {})]) + runs
    done = {_key(r) for r in kept}
    rows: list[dict] = []
    wanted = [c.split(":") for c in args.configs]

    def todo(n: int, key: str, noise: str) -> list[str]:
        return [a for a in args.aligns if (n, partitions[key][0], noise, a) not in done]

    root = Path(tempfile.mkdtemp(prefix="bench_align_e2e_"))
    try:
        for n in args.sizes:
            if not any(todo(n, k, nz) for k, nz in wanted):
                print(f"{n:5d} every configuration is in {args.out}: skipped", flush=True)
                continue
            data = root / f"data_{n}"
            t0 = time.perf_counter()
            cli("synth", data, "--scene", "house", "--frames", n, "--width", args.width,
                "--height", args.height, "--overwrite")  # fmt: skip
            base = root / f"w_{n}"
            cli("embed", base, "--images", data / "images", "--descriptor", "histogram")
            cli("order", base)
            t_prep = time.perf_counter() - t0
            for key, (pname, pargs) in partitions.items():
                noises = [nz for k, nz in wanted if k == key and todo(n, k, nz)]
                if not noises:
                    continue
                pw = root / f"p_{n}_{key}"
                shutil.copytree(base, pw)
                cli("partition", pw, *pargs)
                for noise, opts in NOISE.items():
                    if noise not in noises:
                        continue
                    nw = root / f"n_{n}_{key}_{noise}"
                    shutil.copytree(pw, nw)
                    cfg = {"infer-subset": {"backend_options": opts}}
                    (nw / "merg3r.yaml").write_text(json.dumps(cfg))
                    t1 = time.perf_counter()
                    cli("infer-subset", nw, "--backend", "simulated")
                    t_infer = time.perf_counter() - t1
                    inf = infos(nw)
                    outliers = {int(i) for x in inf for i in json.loads(x["outlier_image_ids"])}
                    sigma_t = opts.get("translation_noise", 0.01) * float(inf[0]["scene_scale"])
                    for aname in todo(n, key, noise):
                        aargs, acfg = ALIGN[aname]
                        (nw / "merg3r.yaml").write_text(json.dumps({**cfg, "align": acfg}))
                        t2 = time.perf_counter()
                        cli("align", nw, "--force", *aargs)
                        t_align = time.perf_counter() - t2
                        cli("eval", nw, "-r", data)
                        m = json.loads((nw / "eval" / "metrics.json").read_text())["cameras"]
                        pairs = read_table(nw / "align" / "pairs.parquet", AlignedPairRow)
                        pairs = pairs.to_pylist()
                        summary = json.loads((nw / "align" / "manifest.json").read_text())
                        summary = summary["summary"]
                        methods: dict[str, int] = {}
                        for p in pairs:
                            methods[p["method"]] = methods.get(p["method"], 0) + 1
                        rows.append({
                            "frames": n, "partition": pname, "noise": noise, "align": aname,
                            "subsets": len(inf), "pairs": len(pairs),
                            "fallbacks": sum(p["fallback"] for p in pairs),
                            "failed": sum(p["method"] == "failed" for p in pairs),
                            "methods": methods, "solver": summary.get("method"),
                            "rejected_frames": summary.get("rejected_frames", 0),
                            "suspect_images": summary.get("suspect_images", 0),
                            "links_tried": summary.get("links_tried", 0),
                            "links": summary.get("links", 0),
                            "sigma_t": sigma_t, "ate": m["trajectory"]["ate"],
                            "ate_inliers": ate(nw, data, outliers),
                            "rre_deg": m["trajectory"]["rre"], "auc30": m["auc"]["AUC@30"],
                            "outlier_frames": len(outliers), "align_s": t_align,
                            "infer_s": t_infer, "prep_s": t_prep,
                        })  # fmt: skip
                        r = rows[-1]
                        print(
                            f"{n:5d} {pname:24s} {noise:8s} {aname:12s} pairs={r['pairs']:3d} "
                            f"{methods} rej={r['rejected_frames']} "
                            f"links={r['links']}/{r['links_tried']} "
                            f"ATE={r['ate']:.4f} ATE*={r['ate_inliers']:.4f}"
                            f" ({r['ate_inliers'] / sigma_t:.2f} sigma_t) RRE={r['rre_deg']:.2f} "
                            f"AUC30={r['auc30']:.1f} t={t_align:.1f}s",
                            flush=True,
                        )
                        _write(args.out, args, runs, kept, rows)
                    shutil.rmtree(nw)
                shutil.rmtree(pw)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print("\n| frames | partition | noise | align | pairs (dense/cameras/hybrid/link) | rejected | "
          "sigma_t | ATE | ATE* | ATE*/sigma_t | RRE (deg) | AUC@30 | align (s) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        m = r["methods"]
        split = (f"{m.get('dense-irls', 0)}/{m.get('cameras', 0)}/{m.get('hybrid', 0)}/"
                 f"{m.get('link', 0)}")  # fmt: skip
        print(f"| {r['frames']} | {r['partition']} | {r['noise']} | {r['align']} | "
              f"{r['pairs']} ({split}) | {r['rejected_frames']} | {r['sigma_t']:.3f} | "
              f"{r['ate']:.3f} | {r['ate_inliers']:.3f} | {r['ate_inliers'] / r['sigma_t']:.2f} | "
              f"{r['rre_deg']:.2f} | {r['auc30']:.1f} | {r['align_s']:.1f} |")  # fmt: skip
    _write(args.out, args, runs, kept, rows)


if __name__ == "__main__":
    main()
