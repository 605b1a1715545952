"""Stage-specific summaries of a workspace's artifacts: pure functions returning JSON-able dicts.

Each ``<stage>_summary(ws)`` reads the stage's artifacts through :mod:`merg3r_flow.store`
(validated) and returns plain numbers, lists and strings; it raises the store's
``ArtifactError`` when an artifact is missing or damaged. ``SUMMARIES`` maps stage names to
them; :func:`eval_summary` reads ``W/eval/metrics.json``. Long lists are capped at
``MAX_LISTED`` entries (the full count is always given).
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.artifacts import artifact_path
from merg3r_flow.inspect.artifacts import finite_or_none
from merg3r_flow.workspace import Workspace

MAX_LISTED = 100


def _stats(values: np.ndarray) -> dict[str, Any]:
    """min / median / mean / max / count of the finite values (``None`` when there are none)."""
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"count": 0, "min": None, "median": None, "mean": None, "max": None}
    return {
        "count": int(a.size),
        "min": finite_or_none(a.min()),
        "median": finite_or_none(np.median(a)),
        "mean": finite_or_none(a.mean()),
        "max": finite_or_none(a.max()),
    }


def _column(table: Any, name: str) -> np.ndarray:
    """A column as numpy (nulls become NaN for numbers, None for objects)."""
    from merg3r_flow.store import column_numpy

    return np.asarray(column_numpy(table.column(name)))


def _nullable_floats(table: Any, name: str) -> np.ndarray:
    return np.array(
        [np.nan if v is None else float(v) for v in table.column(name).to_pylist()],
        dtype=np.float64,
    )


def catalog_names(ws: Workspace) -> dict[int, str]:
    """image_id -> relative path from ``embed/catalog.parquet`` (empty when unreadable)."""
    from merg3r_flow.errors import ArtifactError
    from merg3r_flow.schemas.artifacts import CatalogRow
    from merg3r_flow.store import read_table

    try:
        table = read_table(ws.artifact("embed", "catalog"), CatalogRow)
    except ArtifactError:
        return {}
    return dict(
        zip(table.column("image_id").to_pylist(), table.column("relpath").to_pylist(), strict=True)
    )


def embed_summary(ws: Workspace) -> dict[str, Any]:
    """Images found, usable, bad (with reasons), duplicates; descriptor backend and size."""
    from merg3r_flow.schemas.artifacts import CatalogRow, DescriptorsGroup
    from merg3r_flow.store import open_zarr, read_table

    cat = read_table(ws.artifact("embed", "catalog"), CatalogRow).to_pylist()
    group, attrs = open_zarr(ws.artifact("embed", "descriptors"), DescriptorsGroup)
    bad = [
        {"image_id": r["image_id"], "relpath": r["relpath"], "reason": r["reason"]}
        for r in cat
        if r["status"] == "bad"
    ]
    return {
        "images": len(cat),
        "usable": sum(1 for r in cat if r["usable"]),
        "bad": len(bad),
        "bad_images": bad[:MAX_LISTED],
        "duplicates": sum(1 for r in cat if r["duplicate_of"] is not None),
        "descriptor_backend": attrs.backend,
        "descriptor_dimension": attrs.dimension,
        "descriptors": int(group["descriptors"].shape[0]),
    }


def order_summary(ws: Workspace) -> dict[str, Any]:
    """The pseudo-video: outliers (with reasons), similarity along the path, path optimality."""
    from merg3r_flow.schemas.artifacts import OrderRow, SimilarityGroup
    from merg3r_flow.store import open_zarr, read_table

    rows = read_table(ws.artifact("order", "order"), OrderRow).to_pylist()
    _group, sim = open_zarr(ws.artifact("order", "similarity"), SimilarityGroup)
    names = catalog_names(ws)
    ranked = sorted((r for r in rows if r["rank"] is not None), key=lambda r: r["rank"])
    outliers = [
        {
            "image_id": r["image_id"],
            "relpath": names.get(r["image_id"]),
            "reason": r["outlier_reason"],
        }
        for r in rows
        if r["is_outlier"]
    ]
    links = [
        (r["similarity_to_next"], r["rank"], r["image_id"], nxt["image_id"])
        for r, nxt in itertools.pairwise(ranked)
        if r["similarity_to_next"] is not None
    ]
    weakest = [
        {"rank": rank, "image_id": a, "next_image_id": b, "similarity": finite_or_none(s)}
        for s, rank, a, b in sorted(links)[:5]
    ]
    groups = Counter(int(r["group"]) for r in ranked if r["group"] is not None)
    path_groups = [r["group"] for r in ranked]
    return {
        "images": len(rows),
        "ordered": len(ranked),
        "outliers": len(outliers),
        "outlier_images": outliers[:MAX_LISTED],
        "groups": len(groups),
        "group_sizes": {str(g): groups[g] for g in sorted(groups)},
        "group_runs": sum(1 for _ in itertools.groupby(path_groups)),
        "similarity_to_next": _stats(np.array([s for s, *_ in links], dtype=np.float64)),
        "weakest_links": weakest,
        "representation": sim.representation,
        "path_weight": finite_or_none(sim.path_weight),
        "upper_bound": finite_or_none(sim.upper_bound),
        "gap": finite_or_none(sim.gap),
        "exact": sim.exact,
        "local_search_moves": sim.moves,
    }


def partition_summary(ws: Workspace) -> dict[str, Any]:
    """Subset sizes, overlap images per subset, and the images shared by each pair of subsets."""
    from merg3r_flow.schemas.artifacts import SubsetRow
    from merg3r_flow.store import read_table

    table = read_table(ws.artifact("partition", "subsets"), SubsetRow)
    subset = _column(table, "subset_id").astype(np.int64)
    image = _column(table, "image_id").astype(np.int64)
    overlap = _column(table, "is_overlap").astype(bool)
    ids = np.unique(subset)
    sizes = {int(s): int(np.count_nonzero(subset == s)) for s in ids}
    group_of = dict(
        zip(subset.tolist(), _column(table, "group").astype(np.int64).tolist(), strict=True)
    )
    overlap_images = {int(s): int(np.count_nonzero((subset == s) & overlap)) for s in ids}
    by_image: dict[int, list[int]] = {}
    for s, i in zip(subset.tolist(), image.tolist(), strict=True):
        by_image.setdefault(i, []).append(s)
    shared: Counter[tuple[int, int]] = Counter()
    for subs in by_image.values():
        u = sorted(set(subs))
        for a_i, a in enumerate(u):
            for b in u[a_i + 1 :]:
                shared[(a, b)] += 1
    size_values = np.array(list(sizes.values()), dtype=np.float64)
    return {
        "subsets": len(ids),
        "images": len(by_image),
        "memberships": int(table.num_rows),
        "size": _stats(size_values),
        "sizes": {str(k): v for k, v in sizes.items()},
        "partitioned_groups": len(set(group_of.values())),
        "subset_groups": {str(k): group_of[k] for k in sizes},
        "overlap_images": {str(k): v for k, v in overlap_images.items()},
        "images_in_several_subsets": sum(1 for v in by_image.values() if len(set(v)) > 1),
        "shared_pairs": [
            {"subset_a": a, "subset_b": b, "shared": n} for (a, b), n in sorted(shared.items())
        ][:MAX_LISTED],
        "shared_pair_count": len(shared),
    }


def subset_dirs(ws: Workspace) -> list[Path]:
    """``W/infer-subset``'s unit folders holding a prediction, sorted."""
    return ws.unit_dirs("infer-subset", holding="prediction")


def infer_subset_summary(ws: Workspace) -> dict[str, Any]:
    """Per subset: frames, registered frames, backend and model; damaged subsets reported."""
    from merg3r_flow.errors import ArtifactError
    from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
    from merg3r_flow.store import open_zarr

    subsets: list[dict[str, Any]] = []
    images: set[int] = set()
    registered_images: set[int] = set()
    for folder in subset_dirs(ws):
        entry: dict[str, Any] = {"unit": folder.name, "subset_id": None, "error": None}
        try:
            prediction = artifact_path(folder, "infer-subset", "prediction")
            group, attrs = open_zarr(prediction, SubsetPredictionGroup)
            registered = np.asarray(group["registered"][:], dtype=bool)
            ids = np.asarray(group["image_ids"][:], np.int64)
            images.update(ids.tolist())
            registered_images.update(ids[registered].tolist())
            entry.update(
                subset_id=attrs.subset_id,
                frames=int(registered.size),
                registered=int(registered.sum()),
                backend=attrs.backend,
                model=attrs.model,
                prediction_size=[int(n) for n in group["depth"].shape[1:]],
            )
        except ArtifactError as exc:
            entry["error"] = " ".join(str(exc).split())
        subsets.append(entry)
    ok = [s for s in subsets if s["error"] is None]
    return {
        "subsets": len(subsets),
        "damaged": len(subsets) - len(ok),
        # distinct images (a frame in two subsets counts once), then per-subset totals
        "images": len(images),
        "registered_images": len(registered_images),
        "subset_frames": sum(s["frames"] for s in ok),
        "subset_registered": sum(s["registered"] for s in ok),
        "per_subset": subsets,
    }


def align_summary(ws: Workspace) -> dict[str, Any]:
    """Subsets placed, pairwise residuals, inlier fractions, fallbacks (with reasons)."""
    from merg3r_flow.schemas.artifacts import AlignedCameraRow, AlignedPairRow, AlignedSubsetRow
    from merg3r_flow.store import read_table

    subs = read_table(ws.artifact("align", "subsets"), AlignedSubsetRow).to_pylist()
    pairs_t = read_table(ws.artifact("align", "pairs"), AlignedPairRow)
    cams = read_table(ws.artifact("align", "cameras"), AlignedCameraRow)
    pairs = pairs_t.to_pylist()
    residual = _nullable_floats(pairs_t, "median_residual")
    inliers = _nullable_floats(pairs_t, "inlier_fraction")
    registered = _column(cams, "registered").astype(bool)
    return {
        "subsets": len(subs),
        "aligned": sum(1 for s in subs if s["aligned"]),
        "reference": next((s["subset_id"] for s in subs if s["is_reference"]), None),
        "components": len({s["component"] for s in subs}),
        "per_subset": [
            {
                "subset_id": s["subset_id"],
                "aligned": s["aligned"],
                "is_reference": s["is_reference"],
                "component": s["component"],
                "registered_frames": s["registered_frames"],
                "scale": finite_or_none(s["scale"]),
            }
            for s in subs
        ][:MAX_LISTED],
        "pairs": len(pairs),
        "fallbacks": sum(1 for p in pairs if p["fallback"]),
        "failed": sum(1 for p in pairs if p["method"] == "failed"),
        "methods": dict(Counter(p["method"] for p in pairs)),
        "median_residual": _stats(residual),
        "inlier_fraction": _stats(inliers),
        "per_pair": [
            {
                "subset_a": p["subset_a"],
                "subset_b": p["subset_b"],
                "method": p["method"],
                "fallback": p["fallback"],
                "reason": p["reason"],
                "shared_frames": p["shared_frames"],
                "correspondences": p["correspondences"],
                "inlier_fraction": finite_or_none(p["inlier_fraction"]),
                "median_residual": finite_or_none(p["median_residual"]),
            }
            for p in pairs
        ][:MAX_LISTED],
        "cameras": int(registered.size),
        "registered_cameras": int(registered.sum()),
    }


def match_summary(ws: Workspace) -> dict[str, Any]:
    """Pairs, raw and verified matches, the verified-match ratio, verification methods."""
    from merg3r_flow.schemas.matching import FeaturesGroup, MatchPairRow
    from merg3r_flow.store import open_zarr, read_table

    pairs = read_table(ws.artifact("match", "pairs"), MatchPairRow)
    group, attrs = open_zarr(ws.artifact("embed", "features"), FeaturesGroup)
    offsets = np.asarray(group["offsets"][:], dtype=np.int64)
    raw = _column(pairs, "raw_matches").astype(np.int64)
    verified = _column(pairs, "verified_matches").astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(raw > 0, verified / np.maximum(raw, 1), np.nan)
    return {
        "images": int(max(offsets.size - 1, 0)),
        "extractor": attrs.extractor,
        "keypoints": int(offsets[-1]) if offsets.size else 0,
        "keypoints_per_image": _stats(np.diff(offsets)),
        "pairs": int(pairs.num_rows),
        "raw_matches": int(raw.sum()),
        "verified_matches": int(verified.sum()),
        "verified_ratio": finite_or_none(verified.sum() / raw.sum()) if raw.sum() else None,
        "verified_ratio_per_pair": _stats(ratio),
        "pairs_without_verified": int(np.count_nonzero(verified == 0)),
        "methods": {
            name: int(_column(pairs, name).astype(np.int64).sum())
            for name in ("bidirectional", "one_way", "epipolar")
        },
    }


def track_summary(ws: Workspace) -> dict[str, Any]:
    """Tracks, observations, the track-length histogram, how points were made."""
    from merg3r_flow.schemas.matching import TrackRow
    from merg3r_flow.store import read_table

    tracks = read_table(ws.artifact("track", "tracks"), TrackRow)
    length = _column(tracks, "length").astype(np.int64)
    values, counts = np.unique(length, return_counts=True)
    return {
        "tracks": int(tracks.num_rows),
        "observations": int(length.sum()),
        "length": _stats(length),
        "length_histogram": {str(int(v)): int(c) for v, c in zip(values, counts, strict=True)},
        "methods": dict(Counter(tracks.column("method").to_pylist())),
        "confidence": _stats(_column(tracks, "confidence")),
    }


def bundle_adjust_summary(ws: Workspace) -> dict[str, Any]:
    """Reprojection error before and after (pixels), the loss trace, cameras and points."""
    from merg3r_flow.schemas.bundle import BACameraRow, BAHistoryRow, BAStats
    from merg3r_flow.store import read_json, read_table

    stats = read_json(ws.artifact("bundle-adjust", "stats"), BAStats)
    history = read_table(ws.artifact("bundle-adjust", "history"), BAHistoryRow)
    cams = read_table(ws.artifact("bundle-adjust", "cameras"), BACameraRow)
    loss = _column(history, "loss").astype(np.float64)
    return {
        "solver": stats.solver,
        "camera_model": stats.camera_model,
        "images": stats.images,
        "points": stats.points,
        "registered_cameras": int(_column(cams, "registered").astype(bool).sum()),
        "observations": stats.observations,
        "observations_kept": stats.observations_kept,
        "prefiltered": stats.prefiltered,
        "iterations": stats.iterations,
        "error_before_px": stats.before.model_dump(),
        "error_after_px": stats.after.model_dump(),
        "loss_first": finite_or_none(loss[0]) if loss.size else None,
        "loss_last": finite_or_none(loss[-1]) if loss.size else None,
        "history_rows": int(loss.size),
    }


def export_summary(ws: Workspace) -> dict[str, Any]:
    """What the export wrote (``export/stats.json``), and from ``export/images.parquet`` (when
    the export wrote one) the fate of the catalogued images: how many are registered, how many
    each stage lost, and the first lost images with their stage and reason."""
    from merg3r_flow.export.fates import fate_counts
    from merg3r_flow.schemas.bundle import ExportStats, ImageFateRow
    from merg3r_flow.store import read_json, read_table

    out = read_json(ws.artifact("export", "stats"), ExportStats).model_dump(mode="json")
    if not ws.artifact("export", "images").exists():  # an export of an earlier version
        return out
    rows = read_table(ws.artifact("export", "images"), ImageFateRow).to_pylist()
    counts = fate_counts(rows)
    lost = [
        {k: r[k] for k in ("image_id", "relpath", "stage", "reason")}
        for r in rows
        if not r["registered"]
    ]
    out.update(
        catalogued=counts["catalogued"],
        registered=counts["registered"],
        unregistered_by_stage=counts["unregistered_by_stage"],
        unregistered_images=lost[:MAX_LISTED],
    )
    return out


def eval_summary(ws: Workspace) -> dict[str, Any] | None:
    """Headline metrics of ``W/eval/metrics.json``; ``None`` when it does not exist."""
    from merg3r_flow.eval.evaluate import EvalResult
    from merg3r_flow.store import read_json

    path = ws.root / "eval" / "metrics.json"
    if not path.is_file():
        return None
    result = read_json(path, EvalResult)
    cams = result.cameras
    out: dict[str, Any] = {
        "reference_path": result.reference_path,
        "registered": result.num_registered,
        "reference_images": result.num_reference_images,
        "registered_fraction": finite_or_none(result.registered_fraction),
        **{k: finite_or_none(v) for k, v in {**cams.rra, **cams.rta, **cams.auc}.items()},
    }
    if cams.trajectory is not None:
        t = cams.trajectory.model_dump()
        out.update({k: finite_or_none(t[k]) for k in ("ate", "rte", "rre") if k in t})
    if result.points is not None:
        p = result.points.model_dump()
        out.update(
            {
                f"points_{k}": finite_or_none(p[k])
                for k in ("accuracy_mean", "completion_mean", "normal_consistency_mean")
                if k in p
            }
        )
    return out


SUMMARIES: dict[str, Callable[[Workspace], dict[str, Any]]] = {
    "embed": embed_summary,
    "order": order_summary,
    "partition": partition_summary,
    "infer-subset": infer_subset_summary,
    "align": align_summary,
    "match": match_summary,
    "track": track_summary,
    "bundle-adjust": bundle_adjust_summary,
    "export": export_summary,
}
