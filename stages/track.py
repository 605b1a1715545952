"""Stage ``track``: multi-view tracks from the verified matches, with 3D points and colours.

Union-find over (image, keypoint) nodes of ``match/matches.parquet``; a track holding two
keypoints of one image is split by a greedy union of its edges in decreasing match score (the
count is reported as ``conflicting``). Each observation is lifted with the depth of its image's
primary subset (world units: subset depth times the subset's Sim(3) scale) and weighted by that
subset's confidence; a track's point is the confidence-weighted mean of its lifted observations
(MERG3R Sec. 3.4) and its confidence the mean observation confidence. Tracks without any depth
are triangulated (multi-view DLT, cheirality and angle checks); tracks that neither way gets a
point are dropped (counted as ``failed``) with their observations. Colours are the mean RGB of
the observations in the original images.

Reads: ``match/matches.parquet``, ``match/features.zarr``, ``align/cameras.parquet``,
``align/subsets.parquet``, ``infer-subset/subset_KKKK/prediction.zarr``, ``embed`` (images).
Writes: ``track/observations.parquet`` (:class:`ObservationRow`, sorted by track) and
``track/tracks.parquet`` (:class:`TrackRow`).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.tracks.triangulate import TriangulationOptions


class TrackParams(BaseModel):
    """Parameters of ``merg3r track`` (``triangulation`` is configuration-file only)."""

    model_config = ConfigDict(extra="forbid")

    min_length: int = Field(2, ge=2, description="shortest track kept (observations)")
    depth_interpolation: Literal["nearest", "bilinear"] = Field(
        "bilinear", description="depth and confidence lookup at observations"
    )
    colours: bool = Field(True, description="sample track colours from the images")
    cache_images: int = Field(64, ge=2, description="depth maps kept in memory")
    triangulation: TriangulationOptions = Field(
        default_factory=TriangulationOptions,
        description="DLT acceptance for tracks without depth",
    )


def run(ctx: StageContext) -> StageResult:
    from merg3r_flow.imageio import load_rgb
    from merg3r_flow.matching.verify import sample_grid
    from merg3r_flow.progress import progress_bar
    from merg3r_flow.results import read_aligned
    from merg3r_flow.schemas.matching import MatchRow, ObservationRow, TrackRow
    from merg3r_flow.stages.match import DepthSource, FeatureStore, image_paths
    from merg3r_flow.store import read_table, write_table
    from merg3r_flow.tracks import build_tracks, locate_tracks, sample_colours
    from merg3r_flow.tracks.positions import FROM_DEPTH

    params: TrackParams = ctx.params
    matches = read_table(ctx.inputs["match"] / "matches.parquet", MatchRow)
    col = {k: matches.column(k).to_numpy() for k in ("image_a", "kp_a", "image_b", "kp_b")}
    graph = build_tracks(
        col["image_a"], col["kp_a"], col["image_b"], col["kp_b"],
        matches.column("score").to_numpy().astype(np.float64),
    )  # fmt: skip
    images = read_aligned(ctx.inputs["align"])
    index = images.index()
    feats = FeatureStore(ctx.inputs["match"] / "features.zarr", params.cache_images)
    depth = DepthSource(
        ctx.inputs["infer-subset"], ctx.inputs["align"], images, params.cache_images
    )
    paths = image_paths(ctx.inputs["embed"]) if params.colours else {}

    n_obs = graph.track.size
    xy = np.zeros((n_obs, 2), np.float64)
    z = np.zeros(n_obs, np.float64)
    conf = np.zeros(n_obs, np.float64)
    rgb = np.zeros((n_obs, 3), np.uint8)
    # observations are sorted by (image, keypoint): one contiguous block per image
    starts = np.flatnonzero(np.r_[True, graph.image[1:] != graph.image[:-1]]) if n_obs else []
    bounds = np.r_[starts, n_obs].astype(np.int64)
    with progress_bar("observations", len(starts)) as update:
        spans = zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)
        for done, (lo, hi) in enumerate(spans):
            image_id = int(graph.image[lo])
            pts = feats.keypoints(image_id)[graph.keypoint[lo:hi]].astype(np.float64)
            xy[lo:hi] = pts
            view = depth.view(image_id)
            if view is not None:
                z[lo:hi] = sample_grid(
                    view.depth, view.pred_from_orig, pts, params.depth_interpolation
                ) * float(view.depth_scale)
                if view.confidence is not None:
                    conf[lo:hi] = sample_grid(
                        view.confidence, view.pred_from_orig, pts, params.depth_interpolation
                    )
            if params.colours:
                rgb[lo:hi] = sample_colours(load_rgb(paths[image_id]), pts)
            update(done + 1, len(starts))

    rows = np.array([index[int(i)] for i in graph.image.tolist()], np.int64)
    points = locate_tracks(
        graph.track, graph.num_tracks, xy,
        images.cam_from_world[rows], images.K[rows], z, conf,
        rgb if params.colours else None, params.triangulation,
    )  # fmt: skip
    keep = points.valid & (points.length >= params.min_length)
    new_id = np.cumsum(keep) - 1
    obs = keep[graph.track] if n_obs else np.zeros(0, bool)
    track_of_obs = new_id[graph.track[obs]]
    order = np.argsort(track_of_obs, kind="stable")
    sel = np.flatnonzero(obs)[order]
    write_table(
        ctx.out_dir / "observations.parquet",
        ObservationRow,
        {
            "track_id": track_of_obs[order],
            "image_id": graph.image[sel],
            "keypoint_id": graph.keypoint[sel].astype(np.int32),
            "x": xy[sel, 0].astype(np.float32),
            "y": xy[sel, 1].astype(np.float32),
        },
    )
    kept = np.flatnonzero(keep)
    method = np.where(points.method[kept] == FROM_DEPTH, "depth", "triangulation")
    write_table(
        ctx.out_dir / "tracks.parquet",
        TrackRow,
        {
            "track_id": np.arange(kept.size, dtype=np.int64),
            "x": points.xyz[kept, 0], "y": points.xyz[kept, 1], "z": points.xyz[kept, 2],
            "confidence": points.confidence[kept],
            "length": points.length[kept],
            "r": points.colour[kept, 0], "g": points.colour[kept, 1], "b": points.colour[kept, 2],
            "method": method.tolist(),
        },
    )  # fmt: skip
    lengths = points.length[kept]
    return StageResult(
        outputs=["observations.parquet", "tracks.parquet"],
        summary={
            "matches": matches.num_rows, "tracks": int(kept.size),
            "observations": int(lengths.sum()),
            "conflicting": graph.conflicting, "removed_edges": graph.removed_edges,
            "dropped_singletons": graph.dropped_singletons,
            "from_depth": int((method == "depth").sum()),
            "triangulated": int((method == "triangulation").sum()),
            "failed": int((~points.valid).sum()),
            "short": int((points.valid & (points.length < params.min_length)).sum()),
            "mean_length": round(float(lengths.mean()), 3) if kept.size else 0.0,
        },
    )  # fmt: skip


SPEC = StageSpec(
    name="track",
    help="Multi-view tracks from the verified matches (union-find, conflict splitting), "
    "confidence-weighted 3D points, DLT without depth, colours.",
    params=TrackParams,
    upstream=("embed", "infer-subset", "align", "match"),
    run=run,
)
