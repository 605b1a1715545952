"""``merg3r report``: one self-contained HTML file with a section per finished stage.

Figures are PNG (thumbnails JPEG) embedded as data URIs; the page references no external URL
and opens from disk. Work is bounded for large workspaces: at most ``MAX_THUMBNAILS``
thumbnails, matrices binned to at most ``MAX_MATRIX`` rows, point clouds sampled to
``MAX_PLOT_POINTS``, BA observations sampled to ``MAX_OBSERVATIONS``.

After loading, the page's script sets ``document.body.dataset.images`` (number of ``<img>``)
and ``dataset.imagesLoaded`` (those with ``naturalWidth > 0``), for tests and checks.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.artifacts import artifact_path
from merg3r_flow.errors import UserError
from merg3r_flow.inspect import plots
from merg3r_flow.inspect.collect import inspect_stage
from merg3r_flow.inspect.text import format_value
from merg3r_flow.pipeline import Pipeline
from merg3r_flow.workspace import Workspace

MAX_THUMBNAILS = 64
MAX_MATRIX = 400
MAX_PLOT_POINTS = 30_000
MAX_OBSERVATIONS = 200_000
MAX_SUBSET_PANELS = 16


# --------------------------------------------------------------------------- html helpers


def _img(data: bytes, alt: str, mime: str = "image/png", cls: str = "fig") -> str:
    uri = f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="{uri}">'


def _figure(data: bytes, caption: str) -> str:
    return f"<figure>{_img(data, caption)}<figcaption>{html.escape(caption)}</figcaption></figure>"


def _fmt(value: Any) -> str:
    return format_value(value, max_items=16, brackets=False)


def _records_table(records: list[dict[str, Any]], limit: int = 20) -> str:
    keys = list(dict.fromkeys(k for r in records[:limit] for k in r))
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(r.get(k)))}</td>" for k in keys) + "</tr>"
        for r in records[:limit]
    )
    more = f"<p>... {len(records) - limit} more</p>" if len(records) > limit else ""
    return f"<table><tr>{head}</tr>{body}</table>{more}"


def _cell(value: Any) -> str:
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        return _records_table(value)
    return html.escape(_fmt(value))


def _kv_table(mapping: dict[str, Any]) -> str:
    rows = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{_cell(v)}</td></tr>" for k, v in mapping.items()
    )
    return f'<table class="kv">{rows}</table>'


def _error(message: str) -> str:
    return f'<p class="error">{html.escape(message)}</p>'


# --------------------------------------------------------------------------- readers


def _read_columns(path: Path, schema: Any, columns: list[str]) -> Any:
    """Selected columns of a Parquet artifact (stamp checked), without reading the others."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from merg3r_flow.errors import ArtifactError
    from merg3r_flow.schemas.base import SCHEMA_KEY

    if not path.is_file():
        raise ArtifactError(f"{path}: artifact is missing; run the stage that writes it first")
    try:
        meta = pq.read_schema(path).metadata or {}
        name = meta.get(SCHEMA_KEY.encode(), b"").decode()
        if name != schema.SCHEMA_NAME:
            raise ArtifactError(f"{path}: holds '{name}' where '{schema.SCHEMA_NAME}' was expected")
        return pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowException) as exc:
        raise ArtifactError(f"{path}: unreadable Parquet ({exc})") from exc


def _rank_of(ws: Workspace) -> dict[int, int]:
    """image_id -> pseudo-video rank (outliers follow the ordered images)."""
    from merg3r_flow.schemas.artifacts import OrderRow
    from merg3r_flow.store import read_table

    rows = read_table(ws.artifact("order", "order"), OrderRow).to_pylist()
    ranked = sorted((r for r in rows if r["rank"] is not None), key=lambda r: r["rank"])
    out = {r["image_id"]: i for i, r in enumerate(ranked)}
    for r in rows:
        out.setdefault(r["image_id"], len(out))
    return out


def _cameras(table: Any) -> tuple[np.ndarray, np.ndarray]:
    """(image ids [C], cam_from_world [C, 3, 4]) of the registered rows of a camera table."""
    ids, mats = [], []
    for image_id, reg, T in zip(
        table.column("image_id").to_pylist(),
        table.column("registered").to_pylist(),
        table.column("cam_from_world").to_pylist(),
        strict=True,
    ):
        if reg and T is not None:
            ids.append(image_id)
            mats.append(np.asarray(T, dtype=np.float64).reshape(3, 4))
    return np.asarray(ids, dtype=np.int64), np.asarray(mats, dtype=np.float64).reshape(-1, 3, 4)


def _pool_dense(matrix: np.ndarray, max_side: int) -> tuple[np.ndarray, int]:
    """Max-pool a dense [N, N] matrix to at most ``max_side`` rows; returns (pooled, step)."""
    n = matrix.shape[0]
    step = max(1, math.ceil(n / max_side))
    if step == 1:
        return matrix.astype(np.float64), 1
    m = math.ceil(n / step)
    padded = np.full((m * step, m * step), -np.inf)
    padded[:n, :n] = matrix
    return padded.reshape(m, step, m, step).max(axis=(1, 3)), step


# --------------------------------------------------------------------------- stage sections


def _order_section(ws: Workspace) -> list[str]:
    from merg3r_flow.catalog import check_relpath
    from merg3r_flow.errors import InputError
    from merg3r_flow.schemas.artifacts import CatalogRow, DescriptorsGroup, OrderRow
    from merg3r_flow.schemas.artifacts import SimilarityGroup as Sim
    from merg3r_flow.store import open_zarr, read_table

    out: list[str] = []
    rows = read_table(ws.artifact("order", "order"), OrderRow).to_pylist()
    ranked = sorted((r for r in rows if r["rank"] is not None), key=lambda r: r["rank"])
    outliers = [r for r in rows if r["is_outlier"]]
    relpath = dict(
        (r["image_id"], r["relpath"])
        for r in read_table(ws.artifact("embed", "catalog"), CatalogRow).to_pylist()
    )
    _g, desc = open_zarr(ws.artifact("embed", "descriptors"), DescriptorsGroup)
    root = Path(desc.image_root)
    n_out = min(len(outliers), MAX_THUMBNAILS // 4)
    picked = [ranked[i] for i in plots.even_indices(len(ranked), MAX_THUMBNAILS - n_out)]
    picked += [outliers[i] for i in plots.even_indices(len(outliers), n_out)] if n_out else []
    tiles = []
    for r in picked:
        name = relpath.get(r["image_id"], f"image {r['image_id']}")
        try:  # a catalogue path leaving the image folder is never read
            jpeg = plots.thumbnail_jpeg(root / check_relpath(name))
        except InputError:
            jpeg = None
        reason = r["outlier_reason"] or ""
        label = f"outlier: {reason.split(':')[0]}" if r["is_outlier"] else f"rank {r['rank']}"
        tip = f"{name}: {reason}" if r["is_outlier"] else name
        body = (
            _img(jpeg, name, "image/jpeg", "thumb")
            if jpeg is not None
            else '<div class="missing">unreadable</div>'
        )
        cls = "tile outlier" if r["is_outlier"] else "tile"
        tiles.append(
            f'<div class="{cls}" title="{html.escape(tip)}">{body}'
            f"<span>{html.escape(label)}</span></div>"
        )
    out.append(
        f"<h3>Pseudo-video order ({len(picked)} of {len(rows)} images, evenly sampled; "
        "outliers outlined in red)</h3>"
        f'<div class="thumbs">{"".join(tiles)}</div>'
    )
    group, _sim = open_zarr(ws.artifact("order", "similarity"), Sim)
    image_ids = np.asarray(group["image_ids"][:], dtype=np.int64)
    row_of = {int(i): k for k, i in enumerate(image_ids)}
    path = np.array([row_of[r["image_id"]] for r in ranked if r["image_id"] in row_of])
    if "similarity" in group.array_keys():
        matrix, step = _pool_dense(np.asarray(group["similarity"][:]), MAX_MATRIX)
        matrix[np.isneginf(matrix)] = np.nan
    else:
        nb = np.asarray(group["neighbors"][:], dtype=np.int64)
        vals = np.asarray(group["neighbor_similarity"][:], dtype=np.float64)
        rows_i = np.repeat(np.arange(nb.shape[0]), nb.shape[1])
        keep = nb.ravel() >= 0
        matrix, step = plots.binned_matrix(
            rows_i[keep], nb.ravel()[keep], vals.ravel()[keep], len(image_ids), MAX_MATRIX
        )
    out.append(
        _figure(
            plots.similarity_plot(matrix, path, step),
            "Similarity matrix M with the pseudo-video path",
        )
    )
    return out


def _partition_section(ws: Workspace) -> list[str]:
    from merg3r_flow.schemas.artifacts import SubsetRow
    from merg3r_flow.store import read_table

    table = read_table(ws.artifact("partition", "subsets"), SubsetRow)
    rank_of = _rank_of(ws)
    image = table.column("image_id").to_pylist()
    subset = np.asarray(table.column("subset_id").to_pylist(), dtype=np.int64)
    overlap = np.asarray(table.column("is_overlap").to_pylist(), dtype=bool)
    rank = np.array([rank_of.get(i, -1) for i in image], dtype=np.int64)
    ids, counts = np.unique(subset, return_counts=True)
    sizes = {int(i): int(c) for i, c in zip(ids, counts, strict=True)}
    return [_figure(plots.membership_plot(rank, subset, overlap, sizes), "Subset membership")]


def _infer_section(ws: Workspace) -> list[str]:
    from merg3r_flow.inspect.summaries import subset_dirs
    from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
    from merg3r_flow.store import open_zarr

    folders = subset_dirs(ws)
    picked = [folders[i] for i in plots.even_indices(len(folders), MAX_SUBSET_PANELS)]
    panels = []
    for folder in picked:
        prediction = artifact_path(folder, "infer-subset", "prediction")
        group, attrs = open_zarr(prediction, SubsetPredictionGroup)
        centres = plots.camera_centres(np.asarray(group["cam_from_world"][:]))
        panels.append((attrs.subset_id, centres, np.asarray(group["registered"][:], dtype=bool)))
    caption = f"Cameras of {len(picked)} of {len(folders)} subsets, each in its own frame"
    return [_figure(plots.subset_cameras_plot(panels), caption)]


def _align_section(ws: Workspace) -> list[str]:
    from merg3r_flow.schemas.artifacts import AlignedPairRow
    from merg3r_flow.store import read_table

    pairs = read_table(ws.artifact("align", "pairs"), AlignedPairRow).to_pylist()
    if not pairs:
        return ["<p>No subset pairs (a single subset).</p>"]
    labels = [f"{p['subset_a']}-{p['subset_b']}" for p in pairs]

    def arr(key: str) -> np.ndarray:
        return np.array([np.nan if p[key] is None else p[key] for p in pairs], dtype=np.float64)

    fallback = np.array([p["fallback"] for p in pairs], dtype=bool)
    png = plots.alignment_plot(labels, arr("median_residual"), arr("inlier_fraction"), fallback)
    out = [_figure(png, "Alignment residuals per subset pair")]
    notes = [p for p in pairs if p["fallback"] or p["method"] == "failed"]
    if notes:
        items = "".join(
            f"<li>{p['subset_a']}-{p['subset_b']}: {html.escape(p['method'])} "
            f"({html.escape(p['reason'] or '')})</li>"
            for p in notes[:50]
        )
        out.append(f"<h3>Fallbacks and failures ({len(notes)})</h3><ul>{items}</ul>")
    return out


def _match_section(ws: Workspace) -> list[str]:
    from merg3r_flow.schemas.matching import MatchPairRow
    from merg3r_flow.store import read_table

    pairs = read_table(ws.artifact("match", "pairs"), MatchPairRow)
    rank_of = _rank_of(ws)
    a = np.array([rank_of.get(i, 0) for i in pairs.column("image_a").to_pylist()], np.int64)
    b = np.array([rank_of.get(i, 0) for i in pairs.column("image_b").to_pylist()], np.int64)
    verified = np.asarray(pairs.column("verified_matches").to_pylist(), dtype=np.float64)
    raw = np.asarray(pairs.column("raw_matches").to_pylist(), dtype=np.float64)
    n = max(len(rank_of), 1)
    matrix, step = plots.binned_matrix(
        np.concatenate([a, b]), np.concatenate([b, a]), np.concatenate([verified] * 2), n,
        MAX_MATRIX,
    )  # fmt: skip
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(raw > 0, verified / np.maximum(raw, 1), np.nan)
    return [_figure(plots.match_graph_plot(np.nan_to_num(matrix), step, ratio), "Match graph")]


def _points(path: Path, schema: Any) -> tuple[np.ndarray, np.ndarray]:
    from merg3r_flow.store import column_numpy

    t = _read_columns(path, schema, ["x", "y", "z", "r", "g", "b"])
    idx = plots.subsample_indices(t.num_rows, MAX_PLOT_POINTS)
    t = t.take(idx)
    xyz = np.stack([np.asarray(column_numpy(t.column(c)), np.float64) for c in "xyz"], axis=1)
    rgb = np.stack([np.asarray(column_numpy(t.column(c)), np.uint8) for c in "rgb"], axis=1)
    return xyz, rgb


def _topdown(ws: Workspace, stage: str, xyz: np.ndarray, rgb: np.ndarray | None, title: str) -> str:
    from merg3r_flow.schemas.artifacts import AlignedCameraRow
    from merg3r_flow.schemas.bundle import BACameraRow
    from merg3r_flow.store import read_table

    if stage == "align":
        table = read_table(ws.artifact("align", "cameras"), AlignedCameraRow)
    else:
        table = read_table(ws.artifact("bundle-adjust", "cameras"), BACameraRow)
    ids, T = _cameras(table)
    subset_of = _primary_subsets(ws)
    subset = np.array([subset_of.get(int(i), -1) for i in ids]) if subset_of else None
    png = plots.topdown_plot(plots.camera_centres(T), xyz, rgb, title, subset)
    return _figure(png, title)


def _primary_subsets(ws: Workspace) -> dict[int, int]:
    from merg3r_flow.errors import ArtifactError
    from merg3r_flow.schemas.artifacts import AlignedCameraRow

    try:
        t = _read_columns(
            ws.artifact("align", "cameras"), AlignedCameraRow,
            ["image_id", "primary_subset"],
        )  # fmt: skip
    except ArtifactError:
        return {}
    return {
        i: (s if s is not None else -1)
        for i, s in zip(
            t.column("image_id").to_pylist(), t.column("primary_subset").to_pylist(), strict=True
        )
    }


def _track_section(ws: Workspace) -> list[str]:
    from merg3r_flow.schemas.matching import TrackRow
    from merg3r_flow.store import column_numpy

    path = ws.artifact("track", "tracks")
    t = _read_columns(path, TrackRow, ["length", "confidence", "method"])
    length = np.asarray(column_numpy(t.column("length")), dtype=np.int64)
    conf = np.asarray(column_numpy(t.column("confidence")), dtype=np.float64)
    method = np.asarray(t.column("method").to_pylist(), dtype=object).astype(str)
    out = [_figure(plots.track_plot(length, conf, method), "Track statistics")]
    xyz, rgb = _points(path, TrackRow)
    title = f"Top-down: aligned cameras and track points ({len(xyz)} of {t.num_rows} shown)"
    out.append(_topdown(ws, "align", xyz, rgb, title))
    return out


def _ba_section(ws: Workspace) -> list[str]:
    from merg3r_flow.schemas.bundle import BAHistoryRow, BAObservationRow, BAPointRow
    from merg3r_flow.store import column_numpy, read_table

    h = read_table(ws.artifact("bundle-adjust", "history"), BAHistoryRow)

    def col(t: Any, name: str) -> np.ndarray:
        return np.asarray(column_numpy(t.column(name)), dtype=np.float64)

    obs = _read_columns(
        ws.artifact("bundle-adjust", "observations"),
        BAObservationRow,
        ["error_before", "error_after", "kept"],
    )
    kept = np.flatnonzero(np.asarray(column_numpy(obs.column("kept"))))
    idx = kept[plots.subsample_indices(kept.size, MAX_OBSERVATIONS)]
    before = col(obs, "error_before")[idx]
    after = col(obs, "error_after")[idx]
    png = plots.ba_plot(
        col(h, "iteration"), col(h, "loss"), col(h, "mean_error"), col(h, "median_error"),
        before, after,
    )  # fmt: skip
    out = [_figure(png, "Bundle adjustment: loss curve and reprojection errors")]
    xyz, rgb = _points(ws.artifact("bundle-adjust", "points"), BAPointRow)
    out.append(_topdown(ws, "bundle-adjust", xyz, rgb, f"Top-down after BA ({len(xyz)} points)"))
    return out


def _export_section(ws: Workspace) -> list[str]:
    from merg3r_flow.errors import InputError
    from merg3r_flow.io.ply import read_ply

    path = ws.artifact("export", "dense_ply")
    if not path.is_file():
        return ["<p>No dense cloud was exported.</p>"]
    try:
        cloud = read_ply(path)
    except InputError as exc:
        return [_error(str(exc))]
    xyz = np.asarray(cloud["xyz"], dtype=np.float64)
    idx = plots.subsample_indices(xyz.shape[0], MAX_PLOT_POINTS)
    rgb = np.asarray(cloud["rgb"], dtype=np.uint8)[idx] if "rgb" in cloud else None
    title = f"Top-down: cameras and dense cloud ({idx.size} of {xyz.shape[0]} points shown)"
    return [_topdown(ws, "bundle-adjust", xyz[idx], rgb, title)]


SECTIONS: dict[str, Callable[[Workspace], list[str]]] = {
    "order": _order_section,
    "partition": _partition_section,
    "infer-subset": _infer_section,
    "align": _align_section,
    "match": _match_section,
    "track": _track_section,
    "bundle-adjust": _ba_section,
    "export": _export_section,
}

TITLES = {
    "embed": "Embedding and catalogue",
    "order": "Ordering (pseudo-video)",
    "partition": "Partition into subsets",
    "infer-subset": "Per-subset reconstruction",
    "align": "Subset alignment",
    "match": "Feature matching",
    "track": "Tracks",
    "bundle-adjust": "Bundle adjustment",
    "export": "Export",
}


# --------------------------------------------------------------------------- page

_STYLE = """
body{font-family:system-ui,sans-serif;margin:0 auto;max-width:1200px;padding:1em 2em;color:#222}
h1{font-size:1.6em}h2{border-bottom:2px solid #ccc;padding-top:.6em}h3{font-size:1.05em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ddd;padding:2px 8px;
text-align:left;font-size:.9em;vertical-align:top}table.kv th{background:#f4f4f4}
.fresh{color:#080}.stale{color:#b60}.missing{color:#b00}.error{color:#b00}
figure{margin:.8em 0}figure img{max-width:100%}figcaption{font-size:.85em;color:#555}
.thumbs{display:flex;flex-wrap:wrap;gap:4px}.tile{width:100px;font-size:.7em;text-align:center;
border:2px solid transparent}.tile.outlier{border-color:#d00}.tile span{display:block}
.thumb{max-width:96px;max-height:96px}.warn{background:#fff4d6;padding:.4em}
"""

_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; }
  }
  document.body.dataset.images = String(imgs.length);
  document.body.dataset.imagesLoaded = String(ok);
});
"""


def _stage_html(ws: Workspace, entry: dict[str, Any]) -> str:
    stage = entry["stage"]
    parts = [f'<section id="{stage}"><h2>{html.escape(TITLES.get(stage, stage))}</h2>']
    if entry["state"] != "fresh":
        parts.append(f'<p class="warn">stale: {html.escape(entry["reason"])}</p>')
    m = entry["manifest"]
    parts.append(
        f"<p>finished {html.escape(m['finished_at'])} in {m['wall_time_s']:.1f} s, peak RSS "
        f"{m['peak_rss_bytes'] / 2**20:.0f} MiB, device {html.escape(str(m['device']))}</p>"
    )
    bad = [a for a in entry["artifacts"] if not a["ok"]]
    for a in bad:
        parts.append(_error(f"{a['path']}: {a['error']}"))
    if entry["summary_error"]:
        parts.append(_error(entry["summary_error"]))
    if entry["summary"]:
        parts.append(_kv_table(entry["summary"]))
    if stage in SECTIONS:
        try:
            parts.extend(SECTIONS[stage](ws))
        except UserError as exc:
            parts.append(_error(f"figures unavailable: {' '.join(str(exc).split())}"))
        except Exception as exc:  # zarr/pyarrow failing on an artifact found damaged above
            if not bad:
                raise
            parts.append(_error(f"figures unavailable ({type(exc).__name__}: {exc})"))
    parts.append("</section>")
    return "".join(parts)


def render_report(ws: Workspace, pipeline: Pipeline) -> str:
    """The report's HTML text (a section per stage that has a manifest)."""
    from merg3r_flow.errors import InputError
    from merg3r_flow.inspect.summaries import eval_summary
    from merg3r_flow.staleness import pipeline_status

    if not ws.root.is_dir():
        raise InputError(f"{ws.root}: no such workspace directory; give the scene workspace")
    states = pipeline_status(ws, pipeline)
    rows = "".join(
        f"<tr><td><a href='#{s.stage}'>{s.stage}</a></td><td class='{s.state}'>{s.state}</td>"
        f"<td>{html.escape(s.reason)}</td>"
        f"<td>{'' if s.manifest is None else f'{s.manifest.wall_time_s:.1f} s'}</td>"
        f"<td>{'' if s.manifest is None else f'{s.manifest.peak_rss_bytes / 2**20:.0f} MiB'}"
        "</td></tr>"
        for s in states
    )
    body = [
        f"<h1>merg3r-flow report: {html.escape(ws.root.name)}</h1>",
        f"<p>workspace {html.escape(str(ws.root))}; generated "
        f"{datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}</p>",
        "<table><tr><th>stage</th><th>state</th><th>reason</th><th>time</th><th>peak RSS</th>"
        f"</tr>{rows}</table>",
    ]
    for s in states:
        if s.manifest is None or s.broken:
            continue
        body.append(_stage_html(ws, inspect_stage(ws, s, artifacts=False)))
    try:
        metrics = eval_summary(ws)
    except UserError as exc:
        body.append(f'<section id="eval"><h2>Evaluation</h2>{_error(str(exc))}</section>')
    else:
        if metrics is not None:
            body.append(
                '<section id="eval"><h2>Evaluation against the reference</h2>'
                "<p>RRA/RTA/AUC in percent; ATE/RTE in reference units after Sim(3) alignment; "
                f"RRE in degrees.</p>{_kv_table(metrics)}</section>"
            )
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>merg3r-flow report: {html.escape(ws.root.name)}</title>"
        f"<style>{_STYLE}</style></head><body>{''.join(body)}"
        f"<script>{_SCRIPT}</script></body></html>"
    )


def write_report(ws: Workspace, pipeline: Pipeline, out: Path) -> Path:
    """Render the report and write it (atomically) to ``out``; returns the path."""
    from merg3r_flow.store import atomic_path

    text = render_report(ws, pipeline)
    out = Path(out)
    with atomic_path(out) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return out
