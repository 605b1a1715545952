"""Artifact contracts of ``bundle-adjust`` and ``export``.

Frames and units: the world frame is align's (the BA moves it only by its gauge freedom);
cameras are ``cam_from_world`` 3x4 (OpenCV axes), intrinsics in pixels of each image's original
resolution with OpenCV pixel centres (the centre of the top-left pixel is (0, 0)); the exported
COLMAP model shifts principal points and 2D points by +0.5 (COLMAP centres).
"""

from __future__ import annotations

from typing import ClassVar, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.schemas.base import ArtifactSchema, JsonSchema, TableSchema


class BACameraRow(TableSchema):
    """``bundle-adjust/cameras.parquet``: one refined camera per catalogue image."""

    SCHEMA_NAME: ClassVar[str] = "ba_cameras"
    SCHEMA_VERSION: ClassVar[int] = 1

    image_id: int
    registered: bool = Field(description="has a camera (aligned, and kept by the BA)")
    cam_from_world: list[float] | None = Field(description="3x4 row-major, world frame")
    K: list[float] | None = Field(description="3x3 row-major, original pixels, OpenCV centres")
    k1: float = Field(description="radial distortion (SIMPLE_RADIAL; 0 for PINHOLE)")
    model: str = Field(description="camera model: PINHOLE or SIMPLE_RADIAL")
    camera_id: int | None = Field(description="intrinsics group (shared intrinsics: one group)")
    width: int = Field(description="original image width, pixels")
    height: int = Field(description="original image height, pixels")
    observations: int = Field(description="observations of this image kept by the BA")
    mean_error: float | None = Field(description="mean reprojection error after BA, pixels")


class BAPointRow(TableSchema):
    """``bundle-adjust/points.parquet``: one refined 3D point per kept track (world frame)."""

    SCHEMA_NAME: ClassVar[str] = "ba_points"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARROW_TYPES: ClassVar[dict[str, str]] = {
        "confidence": "float32",
        "mean_error": "float32",
        "r": "uint8",
        "g": "uint8",
        "b": "uint8",
    }

    track_id: int = Field(description="track id of track/tracks.parquet")
    x: float
    y: float
    z: float
    confidence: float = Field(description="track confidence C_l (weight of its residuals)")
    length: int = Field(description="observations kept by the BA")
    mean_error: float = Field(description="mean reprojection error of its kept observations, px")
    r: int
    g: int
    b: int


class BAObservationRow(TableSchema):
    """``bundle-adjust/observations.parquet``: every track observation with its errors."""

    SCHEMA_NAME: ClassVar[str] = "ba_observations"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARROW_TYPES: ClassVar[dict[str, str]] = {
        "keypoint_id": "int32",
        "x": "float32",
        "y": "float32",
        "error_before": "float32",
        "error_after": "float32",
    }

    track_id: int
    image_id: int
    keypoint_id: int = Field(description="keypoint id in embed/features.zarr")
    x: float = Field(description="original pixels, OpenCV centres")
    y: float
    error_before: float = Field(description="reprojection error at the start, pixels")
    error_after: float = Field(description="reprojection error after BA, pixels")
    kept: bool = Field(description="used by the BA (not pre-filtered, camera registered)")


class BAHistoryRow(TableSchema):
    """``bundle-adjust/history.parquet``: the optimisation's trace, one row per logged step."""

    SCHEMA_NAME: ClassVar[str] = "ba_history"
    SCHEMA_VERSION: ClassVar[int] = 1

    iteration: int
    loss: float = Field(
        description="objective: confidence-weighted mean loss, px^lambda (+ the focal prior)"
    )
    learning_rate: float | None = Field(
        description="adam: the learning rate; lm: the Levenberg-Marquardt damping lambda after "
        "the iteration; null for ceres"
    )
    mean_error: float = Field(description="mean reprojection error of kept observations, px")
    median_error: float = Field(description="median reprojection error, px")


class ErrorStats(BaseModel):
    """Reprojection-error statistics of the kept observations, pixels."""

    model_config = ConfigDict(extra="forbid")

    mean: float
    median: float
    p90: float


class BAStats(JsonSchema):
    """``bundle-adjust/stats.json``: before and after statistics of the adjustment."""

    SCHEMA_NAME: ClassVar[str] = "ba_stats"
    SCHEMA_VERSION: ClassVar[int] = 1

    solver: str = Field(description="the solver that ran: lm, adam or ceres ('auto' resolved)")
    camera_model: str
    shared_intrinsics: bool = Field(description="one set of intrinsics for every image")
    intrinsics_groups: int | None = Field(
        None, description="sets of intrinsics refined (shared_intrinsics 'auto': one per camera)"
    )
    images: int = Field(description="cameras optimised")
    points: int = Field(description="points optimised")
    observations: int = Field(description="observations of the input tracks")
    observations_kept: int = Field(description="observations the BA used")
    prefiltered: int = Field(description="observations dropped by the initial-error filter")
    iterations: int
    wall_time_s: float
    before: ErrorStats
    after: ErrorStats


class ExportStats(JsonSchema):
    """``export/stats.json``: what the export wrote."""

    SCHEMA_NAME: ClassVar[str] = "export_stats"
    SCHEMA_VERSION: ClassVar[int] = 1

    model_dir: str = Field(description="COLMAP model folder, relative to export/")
    model_format: str = Field(description="binary or text")
    cameras: int
    images: int
    points: int = Field(description="points3D written")
    observations: int = Field(description="track elements written")
    dense_ply: str | None = Field(description="dense PLY, relative to export/ (null: disabled)")
    dense_points: int
    dense_frames: int = Field(description="frames lifted into the dense cloud")
    voxel_size: float | None = Field(description="de-duplication voxel edge, world units")


#: A stage at which an image can be lost (``ImageFateRow.stage``).
FateStage = Literal[
    "embed", "order", "partition", "infer-subset", "align", "track", "bundle-adjust", "export"
]
#: The values of :data:`FateStage`, in pipeline order.
FATE_STAGES: tuple[str, ...] = get_args(FateStage)


class ImageFateRow(TableSchema):
    """``export/images.parquet``: what became of every catalogued image, one row per row of
    ``embed/catalog.parquet`` (bad files and duplicates included), by ascending ``image_id``.

    An image that is not registered names the first stage that lost it and why, in words taken
    from that stage's artifact (see :mod:`merg3r_flow.export.fates`).
    """

    SCHEMA_NAME: ClassVar[str] = "image_fates"
    SCHEMA_VERSION: ClassVar[int] = 2

    image_id: int = Field(description="catalogue image id (row of embed/catalog.parquet)")
    relpath: str = Field(description="catalogue path relative to the image root (POSIX)")
    registered: bool = Field(description="has a camera in the exported COLMAP model")
    stage: FateStage | None = Field(
        description="first stage that lost the image: embed, order, partition, infer-subset, "
        "align, track, bundle-adjust or export (null: registered)"
    )
    reason: str | None = Field(
        description="one line: why that stage lost it, from its artifact (null: registered)"
    )
    subsets: list[int] = Field(description="partition subsets holding the image (empty: in none)")
    registered_in: list[int] = Field(
        description="subsets whose prediction registered the image (empty: none)"
    )
    primary_subset: int | None = Field(
        description="the subset whose depth and scale align's camera follows (null: no aligned "
        "camera)"
    )
    track_observations: int | None = Field(
        description="observations of the image in the tracks (rows of "
        "bundle-adjust/observations.parquet, kept or not; null: not given to the BA)"
    )
    observations: int | None = Field(
        description="observations of the image kept by the BA (null: not registered)"
    )
    mean_error_px: float | None = Field(
        description="mean reprojection error of its kept observations after BA, pixels (null: "
        "not registered, or no kept observation)"
    )


ALL: list[type[ArtifactSchema]] = [
    BACameraRow,
    BAPointRow,
    BAObservationRow,
    BAHistoryRow,
    BAStats,
    ExportStats,
    ImageFateRow,
]
