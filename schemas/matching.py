"""Artifact contracts of the ``match`` and ``track`` stages.

Images are named by catalogue ``image_id`` (see :mod:`merg3r_flow.schemas.artifacts`); keypoint
ids index the image's keypoints in ``embed/features.zarr`` (0 .. its count - 1). Pixels are in
the ORIGINAL image with OpenCV centres (the centre of the top-left pixel is (0, 0)).
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import Field

from merg3r_flow.schemas.base import ArraySpec, TableSchema, ZarrSchema


class FeaturesGroup(ZarrSchema):
    """``embed/features.zarr``: the local features of every usable image, ragged.

    Image ``i`` (``image_ids[i]``) owns rows ``offsets[i]:offsets[i + 1]`` of ``keypoints``,
    ``descriptors`` and ``scores``; its keypoint id ``k`` is row ``offsets[i] + k``.
    """

    SCHEMA_NAME: ClassVar[str] = "match_features"
    SCHEMA_VERSION: ClassVar[int] = 2
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "image_ids": ArraySpec(dtype="int64", dims=("N",), description="catalogue image ids"),
        "offsets": ArraySpec(
            dtype="int64", dims=("N1",), description="N + 1 row offsets into the keypoint arrays"
        ),
        "sizes": ArraySpec(
            dtype="int64", dims=("N", 2), description="(width, height) of the original image"
        ),
        "keypoints": ArraySpec(
            dtype="float32", dims=("P", 2), description="(x, y), original pixels, OpenCV centres"
        ),
        "descriptors": ArraySpec(
            dtype="float16",
            dims=("P", "D"),
            description="half precision (readers compute in float32): 8,192 SIFT features of "
            "an image take 2 MiB",
        ),
        "scores": ArraySpec(dtype="float32", dims=("P",), description="detection scores"),
    }

    extractor: str = Field(description="feature extractor: aliked, disk, sift or superpoint")
    extractor_options: dict[str, Any] = Field(description="the extractor's resolved options")
    descriptor_dim: int = Field(description="descriptor length D")
    max_keypoints: int = Field(description="most keypoints kept per image")
    resize_max_side: int | None = Field(description="extraction resolution (longest side)")


class MatchPairRow(TableSchema):
    """``match/pairs.parquet``: one row per matched image pair, ``image_a < image_b``."""

    SCHEMA_NAME: ClassVar[str] = "match_pairs"
    SCHEMA_VERSION: ClassVar[int] = 2

    image_a: int
    image_b: int
    subset: int | None = Field(
        description="subset whose k-NN rule chose the pair (null: video, or a pair with an "
        "image that align left unregistered)"
    )
    raw_matches: int = Field(description="matches from the descriptor matcher")
    verified_matches: int = Field(description="matches kept by geometric verification")
    bidirectional: int = Field(description="verified with both depths (two-way reprojection)")
    one_way: int = Field(description="verified with the depth of one image only")
    epipolar: int = Field(description="verified with the epipolar (Sampson) distance")
    fundamental: int = Field(
        description="verified by a RANSAC fundamental matrix (one image had no aligned camera)"
    )
    median_error: float | None = Field(description="median error of the raw matches, pixels")


#: :attr:`MatchRow.method` codes (those of ``merg3r_flow.matching.verify``).
MATCH_METHODS: dict[int, str] = {
    0: "epipolar",
    1: "one_way",
    2: "bidirectional",
    3: "fundamental",
}


class MatchRow(TableSchema):
    """``match/matches.parquet``: the verified matches, grouped by pair (``image_a < image_b``)."""

    SCHEMA_NAME: ClassVar[str] = "matches"
    SCHEMA_VERSION: ClassVar[int] = 2
    ARROW_TYPES: ClassVar[dict[str, str]] = {
        "kp_a": "int32",
        "kp_b": "int32",
        "score": "float32",
        "error": "float32",
        "method": "int8",
    }

    image_a: int
    kp_a: int = Field(description="keypoint id in image_a (embed/features.zarr)")
    image_b: int
    kp_b: int = Field(description="keypoint id in image_b")
    score: float = Field(description="matcher confidence in [0, 1]")
    error: float = Field(description="verification error, original pixels")
    method: int = Field(
        description="verification: 0 epipolar, 1 one-way, 2 bidirectional, 3 fundamental"
    )


class SubsetPairRow(TableSchema):
    """``infer-subset/subset_KKKK/pairs.parquet``: every image pair the subset's backend matched
    and verified itself (the colmap backend on embed's features), ``image_a < image_b``.

    ``match`` reuses these results instead of matching the pair again (a pair with 0 inliers
    failed verification there)."""

    SCHEMA_NAME: ClassVar[str] = "subset_pairs"
    SCHEMA_VERSION: ClassVar[int] = 1

    image_a: int
    image_b: int
    inliers: int = Field(description="verified inlier matches (0: the pair failed)")


class SubsetMatchRow(TableSchema):
    """``infer-subset/subset_KKKK/matches.parquet``: the verified inlier matches of the pairs of
    :class:`SubsetPairRow`, grouped by pair; keypoint ids index ``embed/features.zarr``."""

    SCHEMA_NAME: ClassVar[str] = "subset_matches"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARROW_TYPES: ClassVar[dict[str, str]] = {"kp_a": "int32", "kp_b": "int32"}

    image_a: int
    kp_a: int = Field(description="keypoint id in image_a (embed/features.zarr)")
    image_b: int
    kp_b: int = Field(description="keypoint id in image_b")


class ObservationRow(TableSchema):
    """``track/observations.parquet``: the observations of every track, by track id."""

    SCHEMA_NAME: ClassVar[str] = "track_observations"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARROW_TYPES: ClassVar[dict[str, str]] = {
        "keypoint_id": "int32",
        "x": "float32",
        "y": "float32",
    }

    track_id: int
    image_id: int
    keypoint_id: int = Field(description="keypoint id in embed/features.zarr")
    x: float = Field(description="original pixels, OpenCV centres")
    y: float


class TrackRow(TableSchema):
    """``track/tracks.parquet``: one 3D point per track (world frame of ``align``)."""

    SCHEMA_NAME: ClassVar[str] = "tracks"
    SCHEMA_VERSION: ClassVar[int] = 1
    ARROW_TYPES: ClassVar[dict[str, str]] = {
        "confidence": "float32",
        "r": "uint8",
        "g": "uint8",
        "b": "uint8",
    }

    track_id: int
    x: float
    y: float
    z: float
    confidence: float = Field(
        description="mean observation confidence (depth), or triangulation quality in [0, 1]"
    )
    length: int = Field(description="observations (images) of the track")
    r: int
    g: int
    b: int
    method: Literal["depth", "triangulation"] = Field(
        description="'depth': confidence-weighted mean of lifted observations; "
        "'triangulation': multi-view DLT (no observation had depth)"
    )


class LocalisedCameraRow(TableSchema):
    """``track/cameras.parquet``: every image ``align`` left without a camera, and whether
    ``track`` registered it against the tracks (absolute pose; world frame of ``align``); and
    every aligned image whose pose ``track`` re-localised or dropped because it disagreed with
    the other images' tracks (``aligned`` true; see :mod:`merg3r_flow.tracks.recheck`), or
    moved with its group of cameras (``corrected_group``; :mod:`merg3r_flow.tracks.groups`)."""

    SCHEMA_NAME: ClassVar[str] = "localised_cameras"
    SCHEMA_VERSION: ClassVar[int] = 3

    image_id: int
    aligned: bool = Field(
        description="align gave it a camera, which track re-checked (false: align left it out)"
    )
    agreed: int | None = Field(
        description="correspondences that agreed with the aligned pose (null: not aligned, "
        "or only moved with its camera group)"
    )
    registered: bool = Field(
        description="it has a camera after track (an accepted absolute pose); false for an "
        "aligned image: its camera was dropped"
    )
    cam_from_world: list[float] | None = Field(description="3x4 row-major, world frame")
    K: list[float] | None = Field(description="3x3 row-major, pixels of the original image")
    width: int
    height: int
    correspondences: int = Field(description="2D-3D correspondences with located tracks")
    inliers: int = Field(description="RANSAC inliers of the accepted pose (0 when none)")
    round: int | None = Field(
        description="the localisation pass that registered it (1, 2, ...; null for an "
        "aligned image)"
    )
    reason: str | None = Field(description="why it has no camera (null when it has one)")
    corrected_group: int | None = Field(
        None,
        description="the camera group (track/groups.parquet) that track moved to the "
        "reference group, this camera with it; null otherwise",
    )


class CameraGroupRow(TableSchema):
    """``track/groups.parquet``: the groups of aligned cameras that agree with each other through
    the tracks, largest (the reference) first, and how each was aligned to the reference (see
    :mod:`merg3r_flow.tracks.groups`)."""

    SCHEMA_NAME: ClassVar[str] = "camera_groups"
    SCHEMA_VERSION: ClassVar[int] = 1

    group_id: int = Field(description="0 is the largest group, the reference")
    images: int = Field(description="aligned images in the group")
    subsets: list[int] = Field(description="the primary subsets of its images")
    reference: bool = Field(description="the largest group, whose placement the others join")
    joined: bool = Field(description="it agrees with the reference group, as aligned or once moved")
    moved: bool = Field(description="its cameras were moved (and depths scaled) to the reference")
    correspondences: int | None = Field(
        description="3D-3D correspondences (two observations of one track, both with depth) "
        "with the reference group (null: not compared)"
    )
    agreed: int | None = Field(description="of those, how many agree as align placed them")
    agreed_moved: int | None = Field(description="how many agree once it is moved")
    scale: float | None = Field(description="the move's scale (null: not moved)")
    rotation_deg: float | None = Field(description="the move's rotation angle, degrees")
    world_from_world: list[float] | None = Field(
        description="the move x -> s R x + t as [s, R (9, row-major), t (3)], world frame of align"
    )
    reason: str | None = Field(description="why it was not moved (null: moved, or the reference)")


ALL = [
    FeaturesGroup,
    MatchPairRow,
    MatchRow,
    SubsetPairRow,
    SubsetMatchRow,
    ObservationRow,
    TrackRow,
    LocalisedCameraRow,
    CameraGroupRow,
]
