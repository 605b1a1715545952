"""Artifact contracts of the stages (tables and Zarr groups). ``ALL`` lists them.

Image identity: ``image_id`` is the row of the image in ``embed/catalog.parquet`` (sorted by
relative path, stable across reruns on the same folder); every later artifact refers to images
by ``image_id``.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import Field

from merg3r_flow.schemas.base import ArraySpec, ArtifactSchema, TableSchema, ZarrSchema
from merg3r_flow.schemas.bundle import ALL as BUNDLE_SCHEMAS
from merg3r_flow.schemas.matching import ALL as MATCHING_SCHEMAS


class CatalogRow(TableSchema):
    """``embed/catalog.parquet``: one row per image file found in the input."""

    SCHEMA_NAME: ClassVar[str] = "catalog"
    SCHEMA_VERSION: ClassVar[int] = 1

    image_id: int = Field(description="row index; stable id of the image in all artifacts")
    relpath: str = Field(description="path relative to the image root (POSIX separators)")
    width: int = Field(description="width in pixels after EXIF orientation (0 if bad)")
    height: int = Field(description="height in pixels after EXIF orientation (0 if bad)")
    channels: int = Field(description="stored channels: 1 gray, 2 gray+alpha, 3 RGB, 4 RGBA")
    bit_depth: int = Field(description="stored bits per sample (8, 16, ...)")
    size_bytes: int = Field(description="file size in bytes")
    sha256: str = Field(description="hex SHA-256 of the file bytes")
    duplicate_of: int | None = Field(description="image_id of an identical earlier file")
    status: Literal["ok", "bad"] = Field(description="'bad' rows are skipped (--skip-bad)")
    reason: str | None = Field(description="why the file is bad")
    usable: bool = Field(description="ok and not a duplicate: takes part in reconstruction")


class DescriptorsGroup(ZarrSchema):
    """``embed/descriptors.zarr``: one global descriptor per usable image."""

    SCHEMA_NAME: ClassVar[str] = "descriptors"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "image_ids": ArraySpec(dtype="int64", dims=("N",), description="catalogue image ids"),
        "descriptors": ArraySpec(
            dtype="float32", dims=("N", "D"), description="unit-L2 global descriptors"
        ),
    }

    backend: str = Field(description="descriptor backend name")
    backend_options: dict[str, Any] = Field(description="the backend's resolved options")
    dimension: int = Field(description="descriptor length D")
    image_root: str = Field(description="absolute folder the catalogue relpaths are relative to")


class OrderRow(TableSchema):
    """``order/order.parquet``: the pseudo-video, then the outliers pushed out of it."""

    SCHEMA_NAME: ClassVar[str] = "order"
    SCHEMA_VERSION: ClassVar[int] = 2

    rank: int | None = Field(description="position in the pseudo-video; null for outliers")
    image_id: int
    similarity_to_next: float | None = Field(description="similarity to the next image in order")
    is_outlier: bool
    outlier_reason: str | None
    group: int | None = Field(
        description="detached descriptor group: 0 for the largest group and every image linked "
        "to it, 1, 2, ... for the other groups kept (largest first); null for outliers. A group "
        "need not be contiguous along the path"
    )


class SimilarityGroup(ZarrSchema):
    """``order/similarity.zarr``: the similarity of the usable images and the path's quality.

    Rows and columns follow ``image_ids``. The exact top-k neighbour graph is always stored;
    the dense matrix only up to ``store_dense_max_n`` images.
    """

    SCHEMA_NAME: ClassVar[str] = "similarity"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "image_ids": ArraySpec(dtype="int64", dims=("N",)),
        "neighbors": ArraySpec(
            dtype="int64", dims=("N", "K"), description="row indices of the K most similar"
        ),
        "neighbor_similarity": ArraySpec(dtype="float32", dims=("N", "K")),
        "similarity": ArraySpec(
            dtype="float32", dims=("N", "N"), description="dense matrix M", optional=True
        ),
    }

    representation: str = Field(description="how the path was solved: dense, sparse or graph")
    path_weight: float = Field(description="sum of consecutive similarities along the path")
    upper_bound: float = Field(description="provable upper bound on the best path weight")
    gap: float = Field(description="1 - path_weight / upper_bound")
    construction_weight: float = Field(description="path weight before local search")
    moves: int = Field(description="improving local-search moves")
    exact: bool = Field(description="the path is a proven optimum")
    num_outliers: int


class SubsetRow(TableSchema):
    """``partition/subsets.parquet``: subset membership, one row per (subset, image)."""

    SCHEMA_NAME: ClassVar[str] = "subsets"
    SCHEMA_VERSION: ClassVar[int] = 2

    subset_id: int
    position: int = Field(description="position of the image within its subset")
    image_id: int
    is_overlap: bool = Field(description="shared with the previous or the next subset")
    group: int = Field(
        description="the order group whose sequence the subset partitions (0: the largest group, "
        "with every group too small to be split off); subsets of different groups share no image"
    )


class SubsetPredictionGroup(ZarrSchema):
    """``infer-subset/subset_KKKK/prediction.zarr``: one subset reconstructed on its own.

    Poses are in the subset's own frame and scale (OpenCV axes); intrinsics, depth and
    confidence are at the prediction resolution (h x w); ``pred_from_orig`` maps original-image
    pixels (OpenCV centres) to prediction pixels, and ``K_original`` are the intrinsics at each
    image's original resolution. Depth is z-depth in subset units; confidence 0 = no estimate.
    """

    SCHEMA_NAME: ClassVar[str] = "subset_prediction"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "image_ids": ArraySpec(dtype="int64", dims=("T",), description="catalogue image ids"),
        "cam_from_world": ArraySpec(dtype="float64", dims=("T", 3, 4)),
        "K": ArraySpec(dtype="float64", dims=("T", 3, 3), description="at prediction size"),
        "K_original": ArraySpec(dtype="float64", dims=("T", 3, 3)),
        "pred_from_orig": ArraySpec(dtype="float64", dims=("T", 2, 3)),
        "original_size": ArraySpec(dtype="int64", dims=("T", 2), description="(width, height)"),
        "depth": ArraySpec(dtype="float32", dims=("T", "h", "w")),
        "confidence": ArraySpec(dtype="float32", dims=("T", "h", "w")),
        "registered": ArraySpec(dtype="bool", dims=("T",)),
    }

    subset_id: int
    backend: str
    backend_options: dict[str, Any]
    model: str = Field(description="model name (and variant)")
    version: str = Field(description="model or library version")
    weights_hash: str = Field(description="hash of the weights file, '' when none")
    info: dict[str, Any] = Field(description="backend-specific facts (timings, counts)")


class AlignedSubsetRow(TableSchema):
    """``align/subsets.parquet``: ``world_from_subset`` of every subset, ``x_w = s R x_s + t``."""

    SCHEMA_NAME: ClassVar[str] = "aligned_subsets"
    SCHEMA_VERSION: ClassVar[int] = 1

    subset_id: int
    aligned: bool = Field(description="placed in the world frame (its component is kept)")
    scale: float | None
    rotation: list[float] | None = Field(description="R, 9 values, row-major")
    translation: list[float] | None = Field(description="t, 3 values")
    is_reference: bool
    component: int = Field(description="connected component of the subset graph (0 = kept)")
    registered_frames: int


class AlignedPairRow(TableSchema):
    """``align/pairs.parquet``: the pairwise ``b_from_a`` alignments and their residuals."""

    SCHEMA_NAME: ClassVar[str] = "aligned_pairs"
    SCHEMA_VERSION: ClassVar[int] = 1

    subset_a: int
    subset_b: int
    shared_frames: int = Field(description="images registered in both subsets")
    correspondences: int = Field(description="3D point pairs kept after the confidence filter")
    inlier_fraction: float | None
    median_residual: float | None = Field(description="in subset a's units")
    iterations: int
    fallback: bool = Field(description="solved from the shared cameras, not dense points")
    method: str = Field(
        description="'dense-irls', 'cameras', 'hybrid' or 'failed' (shared frames); 'link' or "
        "'failed-link' (no shared frame: cross-subset matches, align.links)"
    )
    reason: str | None = Field(description="why the fallback was used or the pair failed")
    scale: float | None
    rotation: list[float] | None
    translation: list[float] | None


class AlignedCameraRow(TableSchema):
    """``align/cameras.parquet``: one global camera per image (world frame, original pixels)."""

    SCHEMA_NAME: ClassVar[str] = "aligned_cameras"
    SCHEMA_VERSION: ClassVar[int] = 1

    image_id: int
    registered: bool
    cam_from_world: list[float] | None = Field(description="3x4 row-major, world frame")
    K: list[float] | None = Field(description="3x3 row-major, pixels of the original image")
    width: int
    height: int
    source_subsets: list[int] = Field(description="subsets whose estimates were fused")
    primary_subset: int | None = Field(description="the subset whose depth/scale it follows")


ALL: list[type[ArtifactSchema]] = [
    CatalogRow,
    DescriptorsGroup,
    OrderRow,
    SimilarityGroup,
    SubsetRow,
    SubsetPredictionGroup,
    AlignedSubsetRow,
    AlignedPairRow,
    AlignedCameraRow,
    *MATCHING_SCHEMAS,
    *BUNDLE_SCHEMAS,
]
