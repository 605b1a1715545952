"""Stage ``bundle-adjust``: the paper's confidence-weighted global bundle adjustment.

Minimises ``sum_l C_l sum_i ||y_li - pi_i(x_l)||^0.5`` over every registered camera's rotation,
translation and intrinsics and every track point (MERG3R Sec. 3.6). By default (``--solver
auto``) with Levenberg-Marquardt on that objective (``lm``: at most 20 iterations, numpy, the
points eliminated by the Schur complement; see :mod:`merg3r_flow.bundle.lm`) up to 2,000,000
kept observations, and with Adam beyond (lm needs about 2 KB per observation, Adam about
0.5 KB; the summary's ``solver`` says which ran): the paper's Adam
(``--solver adam``: learning rate 3e-3, 300 steps, cosine annealing, on the normalised
parameterisation of :mod:`merg3r_flow.bundle.params`) stops short of the optimum when the start
is far from it (a scene split into several subsets: lego at 30 per subset, AUC@30 98.50 with
Adam, 100.00 with lm and one set of intrinsics, BENCHMARKS.md). Intrinsics: by default one set
per physical camera (``--shared-intrinsics auto``: one image size and one EXIF make, model and
focal lengths, split where the subsets' focal estimates differ by more than
``auto_focal_spread``), with square pixels (one focal scale, fx / fy kept); ``true`` shares one set,
``false`` gives every image its own (its focal then trades against its depth).
``--solver ceres`` solves the same problem with pycolmap's
Levenberg-Marquardt instead (no confidence weights, Cauchy in place of the power loss; see
:mod:`merg3r_flow.bundle.ceres`). Known intrinsics (``--intrinsics-from`` a COLMAP model or
cameras file, or ``exif``) are fixed or a log-focal prior. Camera models: PINHOLE (fx, fy, cx,
cy; one focal scale unless ``--no-square-pixels``) or SIMPLE_RADIAL (COLMAP's: one focal f,
written as ``fx = fy = f``, and k1). Observations
behind their camera at the start, and with ``--prefilter-px`` those with a larger initial error,
are dropped; tracks left with fewer than 2 observations are dropped; registered images without a
kept observation keep their aligned camera. The result is re-anchored to align's world frame (the
Sim(3) that maps the refined camera centres onto the aligned ones).

The registered cameras are align's and those ``track`` registered against the tracks.

Reads: ``track/observations.parquet``, ``track/tracks.parquet``, ``track/cameras.parquet``,
``align/cameras.parquet``,
``embed/catalog.parquet`` (and the images for ``exif``).
Writes: the artifacts of ``SPEC.outputs`` (cameras, points, observations, history, stats).
The summary's ``behind_after`` counts kept observations whose point ended behind its camera
(infinite errors, left out of the stats).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field, field_validator, model_validator

from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.bundle.options import BAOptions
from merg3r_flow.config import PATH_OR_KEYWORDS
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.schemas.bundle import (
    BACameraRow,
    BAHistoryRow,
    BAObservationRow,
    BAPointRow,
    BAStats,
)
from merg3r_flow.store import column_numpy, float_list

CAMERAS = ArtifactSpec(
    "cameras", "cameras.parquet", "table", BACameraRow,
    help="every image of align's cameras: refined where registered, with its mean error",
)  # fmt: skip
POINTS = ArtifactSpec(
    "points", "points.parquet", "table", BAPointRow, help="the kept tracks' refined points"
)
OBSERVATIONS = ArtifactSpec(
    "observations", "observations.parquet", "table", BAObservationRow,
    help="every track observation in input order: errors before and after (nan where the "
    "image has no camera, inf where the point is behind it) and whether it was kept",
)  # fmt: skip
HISTORY = ArtifactSpec(
    "history", "history.parquet", "table", BAHistoryRow,
    help="the loss: adam every log_every steps and after the last; ceres the start and the end",
)  # fmt: skip
STATS = ArtifactSpec(
    "stats", "stats.json", "json", BAStats,
    help="solver, counts and the errors over the kept observations (finite ones)",
)  # fmt: skip


class BundleAdjustParams(BAOptions):
    """Parameters of ``merg3r bundle-adjust`` (those of :class:`BAOptions`, plus the source of
    known intrinsics)."""

    intrinsics_from: str | None = Field(
        None,
        description="known intrinsics: a COLMAP model folder, a cameras.txt/.bin file, or "
        "'exif' (FocalLengthIn35mmFilm); see intrinsics_mode",
        json_schema_extra={PATH_OR_KEYWORDS: ["exif"]},
    )

    @field_validator("intrinsics_from")
    @classmethod
    def _absolute(cls, value: str | None) -> str | None:
        if value is None or value.strip() == "":
            return None
        return "exif" if value.strip().lower() == "exif" else os.path.abspath(value)

    @model_validator(mode="after")
    def _solver_supports_mode(self) -> BundleAdjustParams:
        self.check_known_intrinsics(self.intrinsics_from is not None)  # ConfigError
        return self


def intrinsics_fingerprint(params: BundleAdjustParams) -> Mapping[str, str]:
    """Fingerprint of the user's COLMAP intrinsics file(s) (none for exif or unset)."""
    from merg3r_flow.hashing import fingerprint_files

    source = params.intrinsics_from
    if source is None or source == "exif":
        return {}
    path = Path(source)
    if path.is_file():
        return {"intrinsics_from": fingerprint_files(path.parent, [path.name])}
    if path.is_dir():
        names = sorted(
            p.name for p in path.iterdir() if p.is_file() and p.stem in ("cameras", "images")
        )
        return {"intrinsics_from": fingerprint_files(path, names)}
    return {"intrinsics_from": "missing"}


def _mean_by(index: np.ndarray, values: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Count and mean of ``values`` grouped by ``index`` (mean nan where the count is 0)."""
    counts = np.bincount(index, minlength=size)
    sums = np.bincount(index, weights=values, minlength=size)
    with np.errstate(invalid="ignore", divide="ignore"):
        return counts, sums / counts


def _known_intrinsics(
    ctx: StageContext[BundleAdjustParams], params: BundleAdjustParams, images: Any
) -> Any:
    from merg3r_flow.bundle import intrinsics_from_colmap, intrinsics_from_exif
    from merg3r_flow.catalog import image_paths
    from merg3r_flow.schemas.artifacts import CatalogRow
    from merg3r_flow.store import read_table

    if params.intrinsics_from is None:
        return None
    if params.intrinsics_from == "exif":
        paths = image_paths(ctx.inputs["embed"])
        return intrinsics_from_exif(
            [paths[int(i)] for i in images.image_ids], images.width, images.height
        )
    catalog = read_table(ctx.input_path("embed", "catalog"), CatalogRow).to_pylist()
    name = {r["image_id"]: r["relpath"] for r in catalog}
    return intrinsics_from_colmap(
        Path(params.intrinsics_from), [name[int(i)] for i in images.image_ids],
        images.width, images.height, params.camera_model,
    )  # fmt: skip


def _camera_keys(ctx: StageContext[BundleAdjustParams], image_ids: np.ndarray) -> np.ndarray:
    """[N] physical-camera key of each image (:attr:`ExifCamera.identity`, numbered), for
    ``shared_intrinsics: auto``."""
    from merg3r_flow.catalog import image_paths
    from merg3r_flow.imageio import exif_camera

    paths = image_paths(ctx.inputs["embed"])
    ids: dict[tuple[Any, Any], int] = {}
    keys = [ids.setdefault(exif_camera(paths[int(i)]).identity, len(ids)) for i in image_ids]
    return np.asarray(keys, np.int64)


def run(ctx: StageContext[BundleAdjustParams]) -> StageResult:
    from merg3r_flow.bundle import BAProblem, bundle_adjust, error_stats
    from merg3r_flow.errors import InputError
    from merg3r_flow.features.base import resolve_torch_device
    from merg3r_flow.results import read_registered
    from merg3r_flow.schemas.artifacts import AlignedCameraRow
    from merg3r_flow.schemas.bundle import ErrorStats
    from merg3r_flow.schemas.matching import ObservationRow, TrackRow
    from merg3r_flow.store import read_table, write_json, write_rows, write_table

    params = ctx.params
    obs_path = ctx.input_path("track", "observations")
    obs = read_table(obs_path, ObservationRow)
    tracks = read_table(ctx.input_path("track", "tracks"), TrackRow)
    o = {k: column_numpy(obs.column(k)) for k in obs.column_names}
    t = {k: column_numpy(tracks.column(k)) for k in tracks.column_names if k != "method"}
    images = read_registered(ctx.inputs["align"], ctx.inputs["track"])
    all_cams = read_table(ctx.input_path("align", "cameras"), AlignedCameraRow).to_pylist()
    if not len(o["track_id"]):
        raise InputError(
            f"{obs_path}: no track observations, nothing to adjust: no two images share a "
            f"matched feature ({len(all_cams)} catalogued); a scene needs at least two "
            f"overlapping images (see `merg3r inspect {ctx.workspace.root} match`)"
        )

    track_ids = t["track_id"].astype(np.int64)
    order = np.argsort(track_ids)
    pos = np.searchsorted(track_ids[order], o["track_id"])
    pos = np.clip(pos, 0, max(len(track_ids) - 1, 0))
    if not len(track_ids) or np.any(track_ids[order][pos] != o["track_id"]):
        raise InputError(f"{obs_path}: observations of tracks missing from tracks.parquet; "
                         "rerun `merg3r track --force`")  # fmt: skip
    obs_point = order[pos]
    index = images.index()
    n = len(images.image_ids)
    row = np.clip(np.searchsorted(images.image_ids, o["image_id"]), 0, max(n - 1, 0))
    has = (images.image_ids[row] == o["image_id"]) if n else np.zeros(len(row), bool)
    obs_camera = np.where(has, row, -1).astype(np.int64)
    problem = BAProblem(
        cam_from_world=images.cam_from_world, K=images.K, k1=np.zeros(n),
        width=images.width, height=images.height,
        points=np.stack([t["x"], t["y"], t["z"]], axis=1).astype(np.float64),
        point_weight=t["confidence"].astype(np.float64),
        obs_camera=obs_camera, obs_point=obs_point,
        obs_xy=np.stack([o["x"], o["y"]], axis=1).astype(np.float64),
        camera_key=_camera_keys(ctx, images.image_ids) if params.shared_intrinsics == "auto"
        else None,
    )  # fmt: skip
    known = _known_intrinsics(ctx, params, images)
    # the Adam solver's torch device ('auto' may resolve to adam on a large problem)
    device = (
        "cpu" if params.solver in ("lm", "ceres") else resolve_torch_device(ctx.device or "auto")
    )
    options = BAOptions.model_validate(params.model_dump(exclude={"intrinsics_from"}))
    result = bundle_adjust(problem, options, known, device=device)

    state, kept = result.state, result.obs_kept
    after = np.where(kept, result.error_after, 0.0)
    cam_count, cam_mean = _mean_by(np.where(kept, obs_camera, n), after, n + 1)
    pt_count, pt_mean = _mean_by(np.where(kept, obs_point, len(track_ids)), after,
                                 len(track_ids) + 1)  # fmt: skip
    K, k1 = state.K(), state.camera_k1()
    cam_rows = []
    for r in sorted(all_cams, key=lambda r: r["image_id"]):
        i = index.get(r["image_id"])
        ok = i is not None
        cam_rows.append({
            "image_id": r["image_id"], "registered": ok,
            "cam_from_world": float_list(state.cam_from_world[i]) if ok else None,
            "K": float_list(K[i]) if ok else None, "k1": float(k1[i]) if ok else 0.0,
            "model": params.camera_model,
            "camera_id": int(state.group[i]) + 1 if ok else None,
            "width": r["width"], "height": r["height"],
            "observations": int(cam_count[i]) if ok else 0,
            "mean_error": float(cam_mean[i]) if ok and cam_count[i] else None,
        })  # fmt: skip
    write_rows(CAMERAS.at(ctx.out_dir), BACameraRow, cam_rows)

    p = np.flatnonzero(result.point_kept)
    write_table(
        POINTS.at(ctx.out_dir),
        BAPointRow,
        {
            "track_id": track_ids[p],
            "x": state.points[p, 0], "y": state.points[p, 1], "z": state.points[p, 2],
            "confidence": t["confidence"][p].astype(np.float32),
            "length": pt_count[p].astype(np.int64),
            "mean_error": pt_mean[p].astype(np.float32),
            "r": t["r"][p], "g": t["g"][p], "b": t["b"][p],
        },
    )  # fmt: skip
    write_table(
        OBSERVATIONS.at(ctx.out_dir),
        BAObservationRow,
        {
            "track_id": o["track_id"].astype(np.int64), "image_id": o["image_id"],
            "keypoint_id": o["keypoint_id"].astype(np.int32),
            "x": o["x"].astype(np.float32), "y": o["y"].astype(np.float32),
            "error_before": result.error_before.astype(np.float32),
            "error_after": result.error_after.astype(np.float32),
            "kept": kept,
        },
    )  # fmt: skip
    write_rows(HISTORY.at(ctx.out_dir), BAHistoryRow, result.history)
    before_stats = error_stats(result.error_before[kept])
    after_stats = error_stats(result.error_after[kept])
    stats = BAStats(
        solver=result.solver, camera_model=params.camera_model,
        shared_intrinsics=result.state.num_groups == 1,
        intrinsics_groups=result.state.num_groups,
        images=int(result.camera_optimised.sum()), points=int(p.size),
        observations=len(kept), observations_kept=int(kept.sum()),
        prefiltered=result.prefiltered, iterations=result.iterations,
        wall_time_s=round(result.wall_time_s, 4),
        before=ErrorStats(**before_stats), after=ErrorStats(**after_stats),
    )  # fmt: skip
    write_json(STATS.at(ctx.out_dir), stats)
    summary: dict[str, Any] = {
        "solver": result.solver, "images": stats.images, "points": stats.points,
        "observations": stats.observations, "observations_kept": stats.observations_kept,
        "prefiltered": stats.prefiltered, "iterations": stats.iterations,
        "before_mean_px": round(before_stats["mean"], 4),
        "before_median_px": round(before_stats["median"], 4),
        "after_mean_px": round(after_stats["mean"], 4),
        "after_median_px": round(after_stats["median"], 4),
        "intrinsics": "aligned" if known is None else f"{known.source} ({params.intrinsics_mode})",
        # kept observations whose point ended behind its camera (infinite error, not in stats)
        "behind_after": int((kept & ~np.isfinite(result.error_after)).sum()),
    }  # fmt: skip
    if "ceres_loss" in result.info:
        summary["ceres_loss"] = result.info["ceres_loss"]
    return StageResult(
        outputs=[a.path for a in (CAMERAS, POINTS, OBSERVATIONS, HISTORY, STATS)],
        summary=summary,
        device=result.device,
    )  # fmt: skip


SPEC = StageSpec(
    name="bundle-adjust",
    help="Global bundle adjustment of cameras, intrinsics and track points (confidence-weighted "
    "power-0.5 loss, Adam with cosine schedule; or pycolmap/Ceres).",
    params=BundleAdjustParams,
    upstream=("embed", "align", "track"),
    run=run,
    external_inputs=intrinsics_fingerprint,
    uses_device=True,
    outputs=(CAMERAS, POINTS, OBSERVATIONS, HISTORY, STATS),
)
