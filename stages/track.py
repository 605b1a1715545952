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

Reads: ``match/matches.parquet``, ``embed/features.zarr``, ``align/cameras.parquet``,
``align/subsets.parquet``, ``infer-subset/subset_KKKK/prediction.zarr``, ``embed`` (images).
Writes: ``track/observations.parquet`` (:class:`ObservationRow`, sorted by track),
``track/tracks.parquet`` (:class:`TrackRow`) and ``track/cameras.parquet``
(:class:`LocalisedCameraRow`: every image align left out, registered here or why not).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.tracks.localise import LocaliseOptions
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
    localise: LocaliseOptions = Field(
        default_factory=LocaliseOptions,
        description="registration of the images align left out, against the tracks",
    )


def _localise(
    params: TrackParams,
    graph: Any,
    xy: np.ndarray,
    z: np.ndarray,
    conf: np.ndarray,
    images: Any,
    lost: dict[int, tuple[int, int]],
) -> tuple[dict[int, dict[str, Any]], np.ndarray, np.ndarray, np.ndarray]:
    """Register the images of ``lost`` (image id -> (width, height)) against the tracks.

    Returns:
        (rows of ``track/cameras.parquet`` by image id, cam_from_world [O, 3, 4] and K [O, 3, 3]
        per observation (NaN for observations of images without a camera), active [O] bool:
        the observations that stay in the tracks: those of registered images, and the inlier
        observations of the images registered here).
    """
    from merg3r_flow.tracks import locate_tracks
    from merg3r_flow.tracks.localise import intrinsics_guess, localise_image

    n_obs = graph.track.size
    cams = np.full((n_obs, 3, 4), np.nan)
    Ks = np.full((n_obs, 3, 3), np.nan)
    # images.image_ids is ascending: each observation's camera row by binary search
    n_cams = len(images.image_ids)
    rows_of = np.clip(np.searchsorted(images.image_ids, graph.image), 0, max(n_cams - 1, 0))
    reg = (images.image_ids[rows_of] == graph.image) if n_cams else np.zeros(n_obs, bool)
    cams[reg], Ks[reg] = images.cam_from_world[rows_of[reg]], images.K[rows_of[reg]]
    active = reg.copy()
    sizes = np.stack([images.width, images.height], axis=1)
    obs_of: dict[int, np.ndarray] = {}
    if n_obs:  # observations are sorted by (image, keypoint): one block per image
        for image_id in lost:
            lo = int(np.searchsorted(graph.image, image_id, side="left"))
            hi = int(np.searchsorted(graph.image, image_id, side="right"))
            obs_of[image_id] = np.arange(lo, hi, dtype=np.int64)
    out: dict[int, dict[str, Any]] = {}
    for image_id, (w, h) in lost.items():
        out[image_id] = {
            "image_id": image_id, "registered": False, "cam_from_world": None, "K": None,
            "width": int(w), "height": int(h), "correspondences": 0, "inliers": 0,
            "round": None,
            "reason": "no verified match with a registered image"
            if len(obs_of.get(image_id, ())) == 0 else None,
        }  # fmt: skip
    pending = [i for i in lost if len(obs_of.get(i, ()))]
    if not params.localise.enabled:
        for i in pending:
            out[i]["reason"] = "not tried (track.localise.enabled is false)"
        return out, cams, Ks, active
    for round_ in range(1, params.localise.rounds + 1):
        if not pending:
            break
        points = locate_tracks(
            graph.track[active], graph.num_tracks, xy[active], cams[active], Ks[active],
            z[active], conf[active], None, params.triangulation,
        )  # fmt: skip
        done = []
        for image_id in pending:
            o = obs_of[image_id]
            o = o[points.valid[graph.track[o]]]
            w, h = lost[image_id]
            guess = intrinsics_guess(w, h, sizes, images.K)
            result = localise_image(xy[o], points.xyz[graph.track[o]], w, h, guess,
                                    params.localise)  # fmt: skip
            row = out[image_id]
            row["correspondences"] = result.correspondences
            if not result.ok:
                row["reason"] = result.reason
                continue
            keep = o[result.inliers]
            cams[obs_of[image_id]], Ks[obs_of[image_id]] = result.cam_from_world, result.K
            active[keep] = True
            row.update(
                registered=True, cam_from_world=_flat(result.cam_from_world), K=_flat(result.K),
                inliers=int(result.inliers.sum()), round=round_, reason=None,
            )  # fmt: skip
            done.append(image_id)
        if not done:
            break
        pending = [i for i in pending if i not in done]
    return out, cams, Ks, active


def _flat(values: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(values, np.float64).reshape(-1)]


def run(ctx: StageContext) -> StageResult:
    from merg3r_flow.catalog import image_paths
    from merg3r_flow.features.store import FeatureStore, features_path
    from merg3r_flow.imageio import load_rgb
    from merg3r_flow.matching.depth_source import DepthSource
    from merg3r_flow.matching.verify import sample_grid
    from merg3r_flow.progress import progress_bar
    from merg3r_flow.results import read_aligned
    from merg3r_flow.schemas.artifacts import AlignedCameraRow
    from merg3r_flow.schemas.matching import (
        LocalisedCameraRow,
        MatchRow,
        ObservationRow,
        TrackRow,
    )
    from merg3r_flow.store import read_table, write_rows, write_table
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
    aligned_rows = read_table(ctx.inputs["align"] / "cameras.parquet", AlignedCameraRow)
    lost = {
        int(r["image_id"]): (int(r["width"]), int(r["height"]))
        for r in aligned_rows.to_pylist()
        if not r["registered"]
    }
    feats = FeatureStore(features_path(ctx.inputs["embed"]), params.cache_images)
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

    localised, cams, Ks, active = _localise(params, graph, xy, z, conf, images, lost)
    write_rows(
        ctx.out_dir / "cameras.parquet", LocalisedCameraRow,
        [localised[i] for i in sorted(localised)],
    )  # fmt: skip
    points = locate_tracks(
        graph.track[active], graph.num_tracks, xy[active], cams[active], Ks[active],
        z[active], conf[active], rgb[active] if params.colours else None, params.triangulation,
    )  # fmt: skip
    keep = points.valid & (points.length >= params.min_length)
    new_id = np.cumsum(keep) - 1
    obs = (keep[graph.track] & active) if n_obs else np.zeros(0, bool)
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
    tried = [r for r in localised.values() if r["correspondences"] > 0]
    return StageResult(
        outputs=["observations.parquet", "tracks.parquet", "cameras.parquet"],
        summary={
            "matches": matches.num_rows, "tracks": int(kept.size),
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
