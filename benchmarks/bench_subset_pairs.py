"""In-subset pairs and mapping options of the ``colmap`` backend, on one subset of a workspace.

What it answers: how much of a subset's matching and mapping time the pairs and the mapper's
options cost, and at what accuracy. Two steps:

1. once (kept in ``--root``): the subset ``--subset`` of workspace ``W`` (which has run
   ``partition``) is matched by the backend itself with its defaults but ``pairing:
   exhaustive``, and its COLMAP database is saved just before mapping (``SavingBackend``); the
   matching time and the seconds per pair are recorded;
2. per variant: a copy of that database keeps the verified geometry and matches of the
   variant's pairs only (the others are deleted), and is mapped by the backend's own mapping
   call with the variant's options. The largest model is scored against ``--reference``
   restricted to the subset's images.

A variant is ``key=value`` terms joined by commas: ``mapper`` (``incremental`` or ``global``),
``ignore`` (1/0: ``ba_ignore_redundant_points``), ``ba`` (``auto``, ``light`` or ``colmap``: the
backend's ``mapping_ba``), ``k`` (retrieval partners per image by the
subset's global descriptors; absent: every pair), ``w`` (also a window of ``w`` along the
subset order, with its long-range steps). Reported: pairs kept, their matching time estimated
at the exhaustive run's seconds per pair (retrieval pairs overlap more, so they cost more per
pair than that average: on the house walk-through 98-116 ms against 89), mapping seconds,
registered images per model, points, AUC@30, RRA@5 and ATE of the largest model. A term left
out takes the backend's default (``mapper=incremental,ignore=1,ba=auto``, every pair; ``auto``
resolves by the number of cameras in the subset's database, as the backend does).

Usage: ``python benchmarks/bench_subset_pairs.py --workspace W --subset 0 --reference DATA
[--variants V ...] [--root DIR] [--out FILE]``. Rows print as they finish; a rerun keeps the
rows of ``--out`` whose variant, resolved with the defaults of this commit, is unchanged and
maps the rest.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
from common import write_results

from merg3r_flow.backends.colmap_db import database_images, position_name
from merg3r_flow.backends.colmap_pairs import exhaustive_pairs, retrieval_pairs, window_pairs
from merg3r_flow.backends.colmap_sfm import Backend, Options

DEFAULT_VARIANTS = [
    "mapper=incremental,ignore=0,ba=colmap",
    "mapper=incremental,ignore=1,ba=colmap",
    "mapper=incremental,ignore=1,ba=light",
    "mapper=global",
    "mapper=incremental,ignore=1,k=30",
    "mapper=incremental,ignore=1,k=20,w=8",
    "mapper=incremental,ignore=1,k=10,w=5",
]


class SavedError(Exception):
    """Raised by :class:`SavingBackend` once the matched database is saved."""


class SavingBackend(Backend):
    """The backend up to mapping: its matched database is copied to ``target``, then it stops."""

    def __init__(self, options: Options, target: Path) -> None:
        super().__init__(options)
        self.target = target

    def _map(self, pycolmap, database, *args, **kwargs):
        shutil.copy(database, self.target)
        raise SavedError


def parse_variant(spec: str) -> dict[str, Any]:
    """``mapper=incremental,ignore=1,k=30`` -> mapper, ignore (bool), ba, k and w (int or None);
    the terms left out take the backend's defaults."""
    defaults = Options()
    out: dict[str, Any] = {
        "mapper": "incremental",
        "ignore": defaults.ba_ignore_redundant_points,
        "ba": defaults.mapping_ba,
        "k": None,
        "w": None,
    }
    for term in spec.split(","):
        key, _, value = term.partition("=")
        if key not in out or not value:
            raise SystemExit(f"--variants {spec!r}: terms are mapper=, ignore=, ba=, k=, w=")
        if key in ("mapper", "ba"):
            out[key] = value
        else:
            out[key] = value == "1" if key == "ignore" else int(value)
    if out["mapper"] not in ("incremental", "global"):
        raise SystemExit(f"--variants {spec!r}: mapper is incremental or global")
    if out["ba"] not in ("auto", "light", "colmap"):
        raise SystemExit(f"--variants {spec!r}: ba is auto, light or colmap")
    return out


def variant_pairs(variant: dict[str, Any], descriptors: np.ndarray) -> np.ndarray:
    """[P, 2] subset positions (i < j) of the pairs a variant keeps."""
    t = len(descriptors)
    if variant["k"] is None:
        return exhaustive_pairs(t)
    parts = [retrieval_pairs(descriptors, variant["k"])]
    if variant["w"]:
        parts.append(window_pairs(t, variant["w"]))
    return np.unique(np.concatenate(parts), axis=0).reshape(-1, 2)


def keep_only(pycolmap: Any, database: Path, pairs: np.ndarray, t: int) -> None:
    """Delete from ``database`` (of ``t`` images) the matches and verified geometry of every
    pair not in ``pairs`` (subset positions)."""
    ids = database_images(pycolmap, database, [position_name(i) for i in range(t)]).image_ids
    keep = {tuple(sorted((int(ids[i]), int(ids[j])))) for i, j in pairs.tolist()}
    db = pycolmap.Database.open(str(database))
    try:
        pair_ids, _geometries = db.read_two_view_geometries()
        for pair_id in pair_ids:
            a, b = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pair_id)))
            if (min(a, b), max(a, b)) not in keep:
                db.delete_two_view_geometry(a, b)
                db.delete_matches(a, b)
    finally:
        db.close()


def score(model: Any, names: list[str], reference: Any) -> dict[str, Any]:
    """AUC@30, RRA@5 and ATE of ``model`` against ``reference`` (a :class:`Reference` of the
    subset's images; the database's position names are mapped back to the subset's)."""
    from merg3r_flow.eval.evaluate import evaluate
    from merg3r_flow.io.colmap import cameras_from_reconstruction

    subset_name = {position_name(i): n for i, n in enumerate(names)}
    for image in model.images.values():
        image.name = subset_name[image.name]
    cam = evaluate(reference, cameras_from_reconstruction(model)).cameras
    return {
        "auc30": round(cam.auc["AUC@30"], 2),
        "rra5": round(cam.rra["RRA@5"], 2),
        "ate": cam.trajectory.ate if cam.trajectory is not None else None,
    }


def subset_reference(reference: Path, names: list[str]) -> Any:
    """The reference at ``reference`` restricted to the subset's images (read once)."""
    from merg3r_flow.io.reference import load_reference

    ref = load_reference(reference)
    return dataclasses.replace(ref, cameras=ref.cameras.select(sorted(names)), video_order=None)


def match_once(workspace: Path, subset_id: int, root: Path) -> dict[str, Any]:
    """Step 1: the subset's exhaustively matched database in ``root`` (made once)."""
    info_path = root / "matched.json"
    if info_path.is_file() and (root / "exhaustive.db").is_file():
        return json.loads(info_path.read_text())
    from merg3r_flow.pipeline import default_pipeline
    from merg3r_flow.runner import stage_units
    from merg3r_flow.workspace import Workspace

    _params, units = stage_units(Workspace(workspace), default_pipeline(), "infer-subset", None)
    chosen = [u for u in units if u.payload.subset_id == subset_id]
    if not chosen:
        raise SystemExit(
            f"--subset {subset_id}: {workspace} has no such subset ({len(units)} subsets)"
        )
    subset = chosen[0].payload
    if subset.descriptors is None:
        raise SystemExit(f"{workspace}: subset {subset_id} has no global descriptors")
    root.mkdir(parents=True, exist_ok=True)
    scratch = root / "scratch"
    scratch.mkdir(exist_ok=True)
    subset = dataclasses.replace(subset, scratch_dir=scratch, report=print)
    target = root / "exhaustive.db.tmp"
    start = time.perf_counter()
    try:
        SavingBackend(Options(pairing="exhaustive"), target).predict(subset)
    except SavedError:
        pass
    else:
        raise SystemExit(f"subset {subset_id}: no pair passed verification; nothing to map")
    seconds = time.perf_counter() - start
    target.replace(root / "exhaustive.db")
    np.save(root / "descriptors.npy", subset.descriptors)
    t = len(subset)
    info = {
        "subset": subset_id,
        "names": [str(n) for n in subset.names],
        "pairs": t * (t - 1) // 2,
        "matching_s": round(seconds, 1),
        "s_per_pair": seconds / max(t * (t - 1) // 2, 1),
    }
    info_path.write_text(json.dumps(info))
    return info


def map_variant(spec: str, root: Path, info: dict[str, Any], reference: Any) -> dict[str, Any]:
    """Step 2 for one variant: its row."""
    import pycolmap

    variant = parse_variant(spec)
    work = root / "variants" / spec.replace(",", "_").replace("=", "")
    shutil.rmtree(work, ignore_errors=True)
    (work / "sparse").mkdir(parents=True)
    database = work / "database.db"
    shutil.copy(root / "exhaustive.db", database)
    pairs = variant_pairs(variant, np.load(root / "descriptors.npy"))
    keep_only(pycolmap, database, pairs, len(info["names"]))
    backend = Backend(
        Options(
            mapper=variant["mapper"],
            ba_ignore_redundant_points=variant["ignore"],
            mapping_ba=variant["ba"],
        )
    )
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    db = pycolmap.Database.open(str(database))
    try:
        single = db.num_cameras() == 1  # as the backend wrote the subset's database
    finally:
        db.close()
    light = backend.light_ba(single)
    start = time.perf_counter()
    try:
        models = backend._map(
            pycolmap, database, work, work / "sparse", variant["mapper"], 3, light
        )
    finally:
        pycolmap.logging.minloglevel = previous
    mapping_s = time.perf_counter() - start
    row: dict[str, Any] = {
        "variant": spec,
        "resolved": variant,
        "pairs": len(pairs),
        "matching_s_est": round(len(pairs) * info["s_per_pair"], 1),
        "mapping_s": round(mapping_s, 1),
        "light_ba": light,
        "models": sorted((int(m.num_reg_images()) for m in models.values()), reverse=True),
    }
    if models:
        best = max(models.values(), key=lambda m: m.num_reg_images())
        row["points"] = int(best.num_points3D())
        row.update(score(best, info["names"], reference))
    shutil.rmtree(work, ignore_errors=True)
    return row


def table(rows: list[dict[str, Any]], info: dict[str, Any]) -> str:
    lines = [
        f"subset {info['subset']}: {len(info['names'])} images, all {info['pairs']:,} pairs "
        f"matched in {info['matching_s']:.1f} s ({1000 * info['s_per_pair']:.0f} ms per pair)",
        "",
        "| variant | pairs | matching s (est.) | mapping s | models | points | AUC@30 | RRA@5 "
        "| ATE |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ate = f"{r['ate']:.3g}" if r.get("ate") is not None else "-"
        lines.append(
            f"| {r['variant']} | {r['pairs']:,} | {r['matching_s_est']:.1f} | "
            f"{r['mapping_s']:.1f} | {r['models']} | {r.get('points', 0):,} | "
            f"{r.get('auc30', '-')} | {r.get('rra5', '-')} | {ate} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, required=True, help="workspace after partition")
    parser.add_argument("--subset", type=int, default=0, help="subset id")
    parser.add_argument("--reference", type=Path, required=True, help="reference dataset")
    parser.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS)
    parser.add_argument("--root", type=Path, default=None, help="default: W/../subset_pairs_K")
    parser.add_argument(
        "--out", type=Path, default=Path("benchmarks/results/bench_subset_pairs.json")
    )
    args = parser.parse_args()
    root = args.root or args.workspace.parent / f"subset_pairs_{args.subset}"
    info = match_once(args.workspace, args.subset, root)
    reference = subset_reference(args.reference, info["names"])
    print(table([], info), flush=True)
    kept: dict[str, dict[str, Any]] = {}
    if args.out.is_file():
        old = json.loads(args.out.read_text())
        if old.get("matched", {}).get("names") == info["names"]:
            kept = {
                r["variant"]: r
                for r in old.get("rows", [])
                if r.get("resolved") == parse_variant(r["variant"])
            }
    rows: list[dict[str, Any]] = []
    for spec in args.variants:
        row = kept.get(spec) or map_variant(spec, root, info, reference)
        rows.append(row)
        print(table([row], info).splitlines()[-1], flush=True)
        write_results(args.out, args, rows=rows, matched=info)
    text = table(rows, info)
    print("\n" + text, flush=True)
    write_results(args.out, args, rows=rows, matched=info, table=text)


if __name__ == "__main__":
    main()
