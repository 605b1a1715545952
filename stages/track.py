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

Images that ``align`` left without a camera but that ``match`` paired with registered images
(their matches verified by a fundamental matrix) are then registered against the tracks: the
tracks are located from the registered images' observations, each such image's observations of
located tracks give 2D-3D correspondences, and an absolute pose (LO-RANSAC, P4Pf when no
registered image of its size gives intrinsics, then refined) is accepted with enough inliers
(:mod:`merg3r_flow.tracks.localise`); its inlier observations join the tracks, its outliers
leave them. Up to ``localise.rounds`` passes run, each on the tracks that the images registered
in the earlier passes extend. Observations of images that stay unregistered are dropped.
Before that, the aligned cameras are grouped by agreement through the tracks (two images
agree when the points their depths give their common tracks coincide), and every group other
than the largest is aligned to it by a robust Sim(3) and moved when that makes its
correspondences agree (a second alignment, :mod:`merg3r_flow.tracks.groups`, ``groups``,
reported in ``track/groups.parquet``: ``align`` placed a stretch by frames that a subset's
reconstruction had folded onto the object's other side); then every aligned camera is
re-checked against the tracks that the other images' depth locates (leave one out,
:mod:`merg3r_flow.tracks.recheck`): a pose that disagrees with them is re-localised against
them, or dropped with its reason (``localise.recheck``).

Reads: ``match/matches.parquet``, ``embed/features.zarr``, ``align/cameras.parquet``,
``align/subsets.parquet``, ``infer-subset/subset_KKKK/prediction.zarr``, ``embed`` (images).
Writes: the artifacts of ``SPEC.outputs`` (observations, tracks, the cameras registered here).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.schemas.matching import (
    CameraGroupRow,
    LocalisedCameraRow,
    ObservationRow,
    TrackRow,
)
from merg3r_flow.tracks.groups import GroupCheckOptions
from merg3r_flow.tracks.localise import LocaliseOptions
from merg3r_flow.tracks.triangulate import TriangulationOptions

OBSERVATIONS = ArtifactSpec(
    "observations", "observations.parquet", "table", ObservationRow,
    help="the kept tracks' observations, sorted by track",
)  # fmt: skip
TRACKS = ArtifactSpec(
    "tracks", "tracks.parquet", "table", TrackRow,
    help="one 3D point per kept track: position, confidence, colour, depth or triangulation",
)  # fmt: skip
CAMERAS = ArtifactSpec(
    "cameras", "cameras.parquet", "table", LocalisedCameraRow,
    help="every image align left out (registered here against the tracks, or why not) and "
    "every aligned camera re-localised, dropped or moved with its group here",
)  # fmt: skip
GROUPS = ArtifactSpec(
    "groups", "groups.parquet", "table", CameraGroupRow,
    help="the groups of aligned cameras that agree through the tracks, and how each was "
    "aligned to the largest",
)  # fmt: skip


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
    localise: LocaliseOptions = Field(
        default_factory=LocaliseOptions,
        description="registration of the images align left out, against the tracks",
    )
    groups: GroupCheckOptions = Field(
        default_factory=GroupCheckOptions,
        description="the groups of aligned cameras that agree through the tracks, aligned to "
        "the largest (a second alignment)",
    )


def run(ctx: StageContext[TrackParams]) -> StageResult:
    from merg3r_flow.catalog import image_paths
    from merg3r_flow.features.store import FeatureStore, features_path
    from merg3r_flow.graphs import index_dtype
    from merg3r_flow.matching.depth_source import DepthSource
    from merg3r_flow.results import read_aligned
    from merg3r_flow.schemas.artifacts import AlignedCameraRow
    from merg3r_flow.schemas.matching import MatchRow
    from merg3r_flow.store import column_numpy, read_table, write_rows, write_table
    from merg3r_flow.tracks import build_tracks, locate_tracks
    from merg3r_flow.tracks.groups import recheck_groups
    from merg3r_flow.tracks.localise import localise_lost_images
    from merg3r_flow.tracks.observations import sample_observations
    from merg3r_flow.tracks.positions import FROM_DEPTH
    from merg3r_flow.tracks.recheck import recheck_aligned

    params = ctx.params
    names = ("image_a", "kp_a", "image_b", "kp_b", "score")
    matches = read_table(ctx.input_path("match", "matches"), MatchRow, columns=names)
    num_matches = matches.num_rows
    # each column leaves the table as it becomes a 4-byte array (image ids as int32: the
    # 30 M matches of a 2,000-frame walk are 600 MB so, not 840 plus the copies)
    col: dict[str, np.ndarray] = {}
    for name in names:
        values = column_numpy(matches.column(name))
        largest = int(values.max()) if values.size else 0
        dtype = np.float32 if name == "score" else index_dtype(largest)
        col[name] = values.astype(dtype, copy=False)
        matches = matches.drop_columns([name])
        del values
    del matches
    graph = build_tracks(col["image_a"], col["kp_a"], col["image_b"], col["kp_b"], col["score"])
    del col
    images = read_aligned(ctx.inputs["align"])
    aligned_rows = read_table(ctx.input_path("align", "cameras"), AlignedCameraRow)
    lost = {
        int(r["image_id"]): (int(r["width"]), int(r["height"]))
        for r in aligned_rows.to_pylist()
        if not r["registered"]
    }
    feats = FeatureStore(features_path(ctx.inputs["embed"]), params.cache_images)
    depth = DepthSource(
        ctx.inputs["infer-subset"], ctx.inputs["align"], images, params.cache_images
    )
    paths = image_paths(ctx.inputs["embed"]) if params.colours else None
    n_obs = graph.track.size
    xy, z, conf, rgb = sample_observations(graph, feats, depth, params.depth_interpolation, paths)
    placed = recheck_groups(graph, xy, z, conf, images, params.groups)
    write_rows(GROUPS.at(ctx.out_dir), CameraGroupRow, placed.rows)
    checked = recheck_aligned(graph, xy, placed.z, conf, placed.images, params.localise)
    z = checked.z
    localised, cams, active = localise_lost_images(
        graph, xy, z, conf, checked.images, lost, params.localise, params.triangulation,
        checked.excluded,
    )  # fmt: skip
    rows = {**placed.camera_rows, **localised, **checked.rows}
    for image_id, row in placed.camera_rows.items():  # re-checked again after the move
        rows[image_id]["corrected_group"] = row["corrected_group"]
    write_rows(CAMERAS.at(ctx.out_dir), LocalisedCameraRow, [rows[i] for i in sorted(rows)])
    sel = slice(None) if active.all() else active
    points = locate_tracks(
        graph.track[sel], graph.num_tracks, xy[sel], cams.take(sel),
        z[sel], conf[sel], rgb[sel] if params.colours else None, params.triangulation,
    )  # fmt: skip
    keep = points.valid & (points.length >= params.min_length)
    new_id = np.cumsum(keep) - 1
    obs = (keep[graph.track] & active) if n_obs else np.zeros(0, bool)
    track_of_obs = new_id[graph.track[obs]]
    order = np.argsort(track_of_obs, kind="stable")
    sel = np.flatnonzero(obs)[order]
    write_table(
        OBSERVATIONS.at(ctx.out_dir),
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
        TRACKS.at(ctx.out_dir),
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
    tried = [r for r in localised.values() if r["correspondences"] > 0]
    return StageResult(
        outputs=[OBSERVATIONS.path, TRACKS.path, CAMERAS.path, GROUPS.path],
        summary={
            "matches": num_matches, "tracks": int(kept.size),
            "observations": int(lengths.sum()),
            "conflicting": graph.conflicting, "removed_edges": graph.removed_edges,
            "dropped_singletons": graph.dropped_singletons,
            "from_depth": int((method == "depth").sum()),
            "triangulated": int((method == "triangulation").sum()),
            "failed": int((~points.valid & (points.length > 0)).sum()),
            "short": int((points.valid & (points.length < params.min_length)).sum()),
            "mean_length": round(float(lengths.mean()), 3) if kept.size else 0.0,
            "unregistered_images": len(localised), "localisation_tried": len(tried),
            "localised_images": sum(bool(r["registered"]) for r in localised.values()),
            "camera_groups": len(placed.rows), "moved_groups": len(placed.moved),
            "rechecked_images": checked.checked,
            "relocalised_images": sum(bool(r["registered"]) for r in checked.rows.values()),
            "dropped_images": sum(not r["registered"] for r in checked.rows.values()),
        },
    )  # fmt: skip


SPEC = StageSpec(
    name="track",
    help="Multi-view tracks from the verified matches (union-find, conflict splitting), "
    "confidence-weighted 3D points, DLT without depth, colours.",
    params=TrackParams,
    upstream=("embed", "infer-subset", "align", "match"),
    run=run,
    outputs=(OBSERVATIONS, TRACKS, CAMERAS, GROUPS),
)
