"""Stage ``export``: the refined reconstruction as a COLMAP model and point clouds.

Writes: the artifacts of ``SPEC.outputs``; what they hold:

- ``export/sparse/0/``: a COLMAP 4 model (binary, or text with ``--model-format text``) of the
  registered bundle-adjusted cameras at each image's original resolution, the images named by
  their catalogue path with their 2D keypoints (the kept observations, or every keypoint with
  ``--keypoints all``) and the point3D each observes, and the BA points with colours, mean
  reprojection errors and tracks. Principal points and 2D points are shifted by +0.5 (COLMAP
  pixel centres). Images sharing a BA intrinsics group share a COLMAP camera. Unregistered
  images are not written (counted as ``unregistered``). See
  :mod:`merg3r_flow.export.colmap_model`.
- ``export/dense.ply`` (``--dense``, default on): every registered frame's depth lifted with its
  refined camera, scaled by its subset's Sim(3) scale, filtered by confidence (default: the
  frame's top half, ``--dense-confidence-percentile 50``), coloured from the original image,
  de-duplicated by voxel (positions, colours and confidences averaged) within a point budget
  (``--dense-max-points``; the voxel doubles when the budget is exceeded). Streamed frame by
  frame: memory is bounded by the budget, not the number of frames. Binary little-endian PLY,
  ``x y z`` float32, ``red green blue`` uchar, ``confidence`` float32. See
  :mod:`merg3r_flow.export.dense`.
- ``export/sparse.ply`` (``--sparse-ply``, default on): the BA points with colours,
  ``confidence`` and ``error`` (pixels).
- ``export/images.parquet`` (:class:`~merg3r_flow.schemas.bundle.ImageFateRow`, always
  written): the fate of every catalogued image, bad files and duplicates included: registered
  (a camera in the model, with its kept observations and mean error after BA) or the first
  stage that lost it (embed, order, partition, infer-subset, align, bundle-adjust, export) and
  why, in words taken from that stage's artifact. See :mod:`merg3r_flow.export.fates`.
- ``export/stats.json`` (:class:`~merg3r_flow.schemas.bundle.ExportStats`).
- ``export/images/`` (``--image-files link|copy|none``, default ``link``): every image of the model
  under the model's image name (its catalogue path, sub-folders kept; extracted video frames
  included), so that nerfstudio's COLMAP dataparser and gsplat's COLMAP parser find them beside
  ``sparse/0``. Symbolic links: relative to targets inside the workspace (video frames under
  ``W/embed/``), absolute to targets outside it (the input folder); copies where links are not
  possible (counted, with a note), and an upright re-encoded copy of an image whose EXIF
  orientation is not the identity (the cameras are those of the displayed image). Written into
  a temporary folder renamed into place when complete. See :mod:`merg3r_flow.export.handoff`.
- ``export/transforms.json`` (``--transforms-json``, default on): a nerfstudio
  ``transforms.json`` of the model's cameras: ``OPENCV`` (k1 of SIMPLE_RADIAL, other
  coefficients 0), ``transform_matrix`` camera-to-world in OpenGL camera axes in the model's
  world frame, principal point in COLMAP pixel centres, intrinsics at the top level where all
  frames agree, ``file_path`` into ``images/``, ``ply_file_path`` the sparse PLY when written.
  See :func:`merg3r_flow.io.transforms_json.write_transforms_json`.
- ``export/database.db`` (``--database``, default off): a COLMAP database of every image's
  keypoints (SIFT descriptors too), the verified matches and their two-view geometries, under
  the model's image names, so that ``colmap mapper`` / ``glomap mapper`` /
  ``pycolmap.incremental_mapping`` reconstruct from our matches; written to a temporary file
  renamed into place. See :mod:`merg3r_flow.export.database`.

Summary: ``unregistered`` counts the usable images without a camera (as before);
``unregistered_by_stage`` (stage -> count, only stages that lost an image) counts every
catalogued image not in the model, bad files and duplicates under ``embed``; ``catalogued``
is the number of catalogue rows.

Automatic voxel edge: ``max(D / sqrt(budget), spacing)``, D the diagonal of the BA points'
1st-99th percentile box and ``spacing`` the median world distance between adjacent depth
samples (``--dense-stride`` included), so that voxels merge overlapping views.

Reads: ``bundle-adjust/{cameras,points,observations}.parquet``, ``embed/catalog.parquet``
(names, image files, bad and duplicate files), ``embed/features.zarr`` (``--keypoints all``,
``--database``), ``match/matches.parquet`` (``--database``),
``align/cameras.parquet`` and ``align/subsets.parquet`` (primary subset and scale, components),
``infer-subset/*/prediction.zarr`` (depth, registered frames), ``order/order.parquet``
(outliers), ``partition/subsets.parquet`` (subset membership) and ``track/cameras.parquet``
(the images track registered against the tracks, or why not).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.schemas.bundle import ExportStats, ImageFateRow

log = logging.getLogger(__name__)

MODEL = ArtifactSpec(
    "model", "sparse", "colmap", help="the COLMAP model folder (the model itself in sparse/0)"
)
FATES = ArtifactSpec(
    "images", "images.parquet", "table", ImageFateRow,
    help="the fate of every catalogued image: registered, or the stage that lost it and why",
)  # fmt: skip
SPARSE_PLY = ArtifactSpec(
    "sparse_ply", "sparse.ply", "ply", optional=True,
    help="the BA points with colours, confidence and error (--sparse-ply)",
)  # fmt: skip
DENSE_PLY = ArtifactSpec(
    "dense_ply", "dense.ply", "ply", optional=True,
    help="the dense cloud: subset depth lifted with the refined cameras, voxel de-duplicated "
    "(--dense)",
)  # fmt: skip
STATS = ArtifactSpec("stats", "stats.json", "json", ExportStats, help="model and cloud counts")
IMAGE_FILES = ArtifactSpec(
    "image_files", "images", "file", optional=True,
    help="the registered images under the model's names: links, or copies (--image-files)",
)  # fmt: skip
TRANSFORMS = ArtifactSpec(
    "transforms", "transforms.json", "file", optional=True,
    help="nerfstudio transforms.json of the model's cameras (--transforms-json)",
)  # fmt: skip

DATABASE = ArtifactSpec(
    "database", "database.db", "file", optional=True,
    help="a COLMAP database of every image's keypoints and the verified matches, for "
    "colmap/glomap mappers (--database)",
)  # fmt: skip

MODEL_DIR = f"{MODEL.path}/0"


class ExportParams(BaseModel):
    """Parameters of ``merg3r export``."""

    model_config = ConfigDict(extra="forbid")

    model_format: Literal["binary", "text"] = Field(
        "binary", description="COLMAP model files: binary (.bin) or text (.txt)"
    )
    camera_model: Literal["auto", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL"] = Field(
        "auto",
        description="COLMAP camera model: 'auto' = the BA's (PINHOLE, or SIMPLE_RADIAL with k1); "
        "SIMPLE_PINHOLE needs fx ~ fy",
    )
    per_image_cameras: bool = Field(
        False, description="one COLMAP camera per image even where the BA shared intrinsics"
    )
    keypoints: Literal["observed", "all"] = Field(
        "observed",
        description="2D points per image: the BA's kept observations, or all keypoints of "
        "embed/features.zarr (unobserved ones unlinked)",
    )
    sparse_ply: bool = Field(True, description="also write the BA points as sparse.ply")
    dense: bool = Field(True, description="write the dense cloud dense.ply")
    dense_stride: int = Field(1, ge=1, description="pixel step on the depth grid")
    dense_confidence_percentile: float | None = Field(
        50.0,
        ge=0.0,
        lt=100.0,
        description="keep depth pixels at or above this per-frame confidence percentile "
        "(0: every valid pixel)",
    )
    dense_min_confidence: float = Field(0.0, ge=0.0, description="absolute confidence floor")
    dense_max_points: int = Field(2_000_000, ge=1, description="point budget of dense.ply")
    voxel_size: float | None = Field(
        None, gt=0.0, description="de-duplication voxel edge, world units (default: automatic)"
    )
    dense_colours: bool = Field(True, description="colour dense points from the images")
    cache_images: int = Field(2, ge=1, description="depth maps kept in memory")
    image_files: Literal["link", "copy", "none"] = Field(
        "link",
        description="images/ beside the model, under the model's names: symbolic links "
        "(copies where links are not possible), copies, or none",
    )
    transforms_json: bool = Field(
        True, description="also write a nerfstudio transforms.json (file paths into images/)"
    )
    database: bool = Field(
        False,
        description="also write database.db: a COLMAP database of every image's keypoints and "
        "the verified matches with their two-view geometries, for colmap/glomap mappers",
    )


def _keypoint_reader(embed_dir: Path) -> Any:
    from merg3r_flow.errors import InputError
    from merg3r_flow.features.store import FeatureStore, features_path

    path = features_path(embed_dir)
    if not path.exists():
        raise InputError(f"{path}: missing; --keypoints all needs it, rerun `merg3r embed`")
    return FeatureStore(path, cache=2).keypoints


def _write_sparse_ply(path: Path, bundle: Any) -> None:
    from merg3r_flow.io.ply import write_ply

    pts = bundle.points
    write_ply(
        path,
        pts.xyz.astype(np.float32),
        rgb=pts.rgb,
        extra={"confidence": pts.confidence, "error": pts.mean_error},
    )


def _check_images(paths: dict[int, Path], image_ids: np.ndarray) -> None:
    from merg3r_flow.errors import InputError

    for image_id in image_ids.tolist():
        path = paths.get(int(image_id))
        if path is None:
            raise InputError(
                f"embed/catalog.parquet: image {image_id} is not usable; rerun the pipeline"
            )
        if not path.is_file():
            raise InputError(
                f"{path}: image file is gone (needed for dense colours); restore it or pass "
                "--no-dense-colours"
            )


def _origin(bundle: Any) -> np.ndarray:
    if len(bundle.points):
        return np.median(bundle.points.xyz, axis=0)
    pose = bundle.cameras.cam_from_world
    centres = -np.einsum("nji,nj->ni", pose[:, :, :3], pose[:, :, 3])
    return np.median(centres, axis=0) if len(centres) else np.zeros(3)


def _dense(ctx: StageContext[ExportParams], bundle: Any) -> tuple[Any, float]:
    """(DenseResult, voxel edge used at the start) of the registered frames."""
    from merg3r_flow.catalog import image_paths
    from merg3r_flow.errors import InputError, option_hint
    from merg3r_flow.export.dense import DenseOptions, build_dense, iter_frames, sample_spacing
    from merg3r_flow.export.voxel import VoxelAccumulator, auto_voxel_size
    from merg3r_flow.imageio import load_rgb
    from merg3r_flow.matching.depth_source import DepthSource
    from merg3r_flow.progress import progress_bar
    from merg3r_flow.results import read_aligned

    params = ctx.params
    options = DenseOptions(
        stride=params.dense_stride,
        confidence_percentile=params.dense_confidence_percentile,
        min_confidence=params.dense_min_confidence,
        max_points=params.dense_max_points,
        voxel_size=params.voxel_size,
    )
    cameras = bundle.cameras
    images_of = None
    if params.dense_colours:
        paths = image_paths(ctx.inputs["embed"])
        _check_images(paths, cameras.image_ids)

        def images_of(image_id: int) -> np.ndarray:
            return load_rgb(paths[image_id])

    source = DepthSource(
        ctx.inputs["infer-subset"],
        ctx.inputs["align"],
        read_aligned(ctx.inputs["align"]),
        params.cache_images,
    )
    voxel = options.voxel_size
    if voxel is None:
        spacing = sample_spacing(cameras, source.view, options.stride)
        voxel = auto_voxel_size(bundle.points.xyz, options.max_points, spacing)
    if voxel is None:
        raise InputError(
            f"{ctx.inputs['bundle-adjust']}: no points and no depth to size the voxels from; "
            f"pass {option_hint('export', 'voxel_size', 'SIZE')} or "
            f"{option_hint('export', 'dense', False)}"
        )
    accumulator = VoxelAccumulator(voxel, options.max_points, origin=_origin(bundle))
    n = len(cameras)
    with progress_bar("dense", n) as update:

        def frames() -> Any:
            for done, frame in enumerate(iter_frames(cameras, source.view, images_of, options)):
                yield frame
                update(done + 1, n)

        result = build_dense(frames(), accumulator)
    return result, voxel


def _write_fates(
    ctx: StageContext[ExportParams], rec: Any, names: dict[int, str]
) -> dict[str, Any]:
    """Write ``images.parquet`` for the model ``rec``; returns :func:`fate_counts`."""
    from merg3r_flow.export.fates import fate_counts, image_fates, read_fate_inputs, write_fates

    image_of = {name: i for i, name in names.items()}
    exported = [image_of[image.name] for image in rec.images.values() if image.name in image_of]
    rows = image_fates(read_fate_inputs(ctx.inputs, exported))
    write_fates(FATES.at(ctx.out_dir), rows)
    return fate_counts(rows)


def _write_handoff(
    ctx: StageContext[ExportParams], rec: Any, names: dict[int, str]
) -> dict[str, Any]:
    """``images/`` and ``transforms.json`` (see :mod:`merg3r_flow.export.handoff`), or the
    removal of an earlier run's where not wanted; returns the summary entries."""
    from merg3r_flow.catalog import image_paths
    from merg3r_flow.export.handoff import image_sources, write_images, write_transforms
    from merg3r_flow.store import remove_path

    params = ctx.params
    summary: dict[str, Any] = {"images_mode": params.image_files}
    folder = IMAGE_FILES.at(ctx.out_dir)
    if params.image_files == "none":
        remove_path(folder)  # no stale folder of an earlier run
    else:
        sources = image_sources(rec, image_paths(ctx.inputs["embed"]), names)
        counts = write_images(folder, sources, params.image_files, ctx.workspace.root)
        summary.update(
            images_linked=counts.linked, images_copied=counts.copied,
            images_oriented=counts.oriented, images_link_fallbacks=counts.link_fallbacks,
        )  # fmt: skip
        for note in counts.notes:
            log.warning("export: %s", note)
            summary["images_note"] = note
    transforms = TRANSFORMS.at(ctx.out_dir)
    if params.transforms_json:
        ply = SPARSE_PLY.path if params.sparse_ply else None
        summary["transforms_frames"] = write_transforms(
            transforms, rec, image_dir=IMAGE_FILES.path, ply_file=ply
        )
    else:
        transforms.unlink(missing_ok=True)
    return summary


def _write_database(
    ctx: StageContext[ExportParams], rec: Any, catalogue: dict[int, tuple[str, int, int]]
) -> dict[str, Any]:
    """``database.db`` (see :mod:`merg3r_flow.export.database`), written atomically, or the
    removal of an earlier run's where not wanted; returns the summary entries."""
    from merg3r_flow.export.database import write_database
    from merg3r_flow.features.store import FeatureStore, features_path
    from merg3r_flow.schemas.matching import MatchRow
    from merg3r_flow.store import atomic_path, column_numpy, read_table, remove_path

    params = ctx.params
    final = DATABASE.at(ctx.out_dir)
    if not params.database:
        remove_path(final)
        return {}
    feats = FeatureStore(features_path(ctx.inputs["embed"]), cache=4)
    table = read_table(
        ctx.input_path("match", "matches"), MatchRow, columns=("image_a", "kp_a", "image_b", "kp_b")
    )
    matches = {k: column_numpy(table.column(k)) for k in table.column_names}
    with atomic_path(final) as tmp:
        counts = write_database(
            tmp, rec,
            names={i: c[0] for i, c in catalogue.items()},
            sizes={i: (c[1], c[2]) for i, c in catalogue.items()},
            keypoints_of=feats.keypoints,
            descriptors_of=feats.descriptors if feats.attrs.extractor == "sift" else None,
            image_ids=feats.image_ids[np.isin(feats.image_ids, list(catalogue))],
            matches=matches,
        )  # fmt: skip
    return {
        "database_images": counts.images, "database_cameras": counts.cameras,
        "database_pairs": counts.pairs, "database_matches": counts.matches,
        "database_calibrated_pairs": counts.calibrated_pairs,
    }  # fmt: skip


def run(ctx: StageContext[ExportParams]) -> StageResult:
    from merg3r_flow.export.colmap_model import build_model, write_model
    from merg3r_flow.export.inputs import check_sizes, read_bundle, read_catalogue
    from merg3r_flow.io.ply import write_ply
    from merg3r_flow.store import write_json

    params = ctx.params
    bundle = read_bundle(ctx.inputs["bundle-adjust"])
    catalogue = read_catalogue(ctx.inputs["embed"])
    check_sizes(bundle.cameras, catalogue)
    names = {i: name for i, (name, _w, _h) in catalogue.items()}
    keypoints_of = _keypoint_reader(ctx.inputs["embed"]) if params.keypoints == "all" else None
    rec, counts = build_model(
        bundle,
        names,
        camera_model=params.camera_model,
        per_image=params.per_image_cameras,
        keypoints=params.keypoints,
        keypoints_of=keypoints_of,
    )
    write_model(
        rec, ctx.out_dir / Path(MODEL_DIR).parent, binary=params.model_format == "binary",
        subdir=Path(MODEL_DIR).name,
    )  # fmt: skip
    outputs = [MODEL.path]
    fates = _write_fates(ctx, rec, names)
    outputs.append(FATES.path)
    for cloud_spec, wanted in ((SPARSE_PLY, params.sparse_ply), (DENSE_PLY, params.dense)):
        if not wanted:
            cloud_spec.at(ctx.out_dir).unlink(missing_ok=True)  # no stale cloud of an earlier run
    if params.sparse_ply:
        _write_sparse_ply(SPARSE_PLY.at(ctx.out_dir), bundle)
        outputs.append(SPARSE_PLY.path)
    summary: dict[str, Any] = {}
    dense_points = dense_frames = 0
    voxel_size = None
    if params.dense:
        result, start_voxel = _dense(ctx, bundle)
        cloud = result.cloud
        write_ply(
            DENSE_PLY.at(ctx.out_dir),
            cloud.xyz.astype(np.float32),
            rgb=cloud.rgb,
            extra={"confidence": cloud.confidence},
        )
        outputs.append(DENSE_PLY.path)
        dense_points, dense_frames, voxel_size = len(cloud), result.frames, cloud.voxel_size
        summary.update(
            dense_points_lifted=result.points_in,
            dense_frames_without_depth=result.frames_without_depth,
            dense_dropped=result.dropped,
            dense_coarsenings=result.coarsenings,
            dense_start_voxel=round(float(start_voxel), 9),
        )
    summary.update(_write_handoff(ctx, rec, names))
    summary.update(_write_database(ctx, rec, catalogue))
    outputs += [a.path for a in (IMAGE_FILES, TRANSFORMS, DATABASE) if a.at(ctx.out_dir).exists()]
    stats = ExportStats(
        model_dir=MODEL_DIR,
        model_format=params.model_format,
        cameras=counts.cameras,
        images=counts.images,
        points=counts.points,
        observations=counts.observations,
        dense_ply=DENSE_PLY.path if params.dense else None,
        dense_points=dense_points,
        dense_frames=dense_frames,
        voxel_size=voxel_size,
    )
    write_json(STATS.at(ctx.out_dir), stats)
    outputs.append(STATS.path)
    return StageResult(
        outputs=outputs,
        summary={
            "cameras": counts.cameras, "images": counts.images,
            "unregistered": bundle.cameras.unregistered,
            "unregistered_by_stage": fates["unregistered_by_stage"],
            "catalogued": fates["catalogued"], "points": counts.points,
            "points_without_observations": counts.points_without_observations,
            "observations": counts.observations, "points2D": counts.points2d,
            "dense_points": dense_points, "dense_frames": dense_frames,
            "voxel_size": voxel_size, **summary,
        },
    )  # fmt: skip


SPEC = StageSpec(
    name="export",
    help="COLMAP model of the bundle-adjusted cameras and points (binary or text), dense "
    "coloured point cloud from the refined cameras and subset depth, sparse PLY.",
    params=ExportParams,
    upstream=(
        "embed",
        "order",
        "partition",
        "infer-subset",
        "align",
        "match",
        "track",
        "bundle-adjust",
    ),
    run=run,
    outputs=(MODEL, FATES, SPARSE_PLY, DENSE_PLY, STATS, IMAGE_FILES, TRANSFORMS, DATABASE),
)
