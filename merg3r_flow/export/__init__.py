"""The engine of the ``export`` stage: COLMAP model, dense and sparse point clouds."""

from __future__ import annotations

from merg3r_flow.export.colmap_model import (
    ColmapCamera,
    ModelCounts,
    build_model,
    colmap_intrinsics,
    group_cameras,
    write_model,
)
from merg3r_flow.export.dense import (
    DenseFrame,
    DenseOptions,
    DenseResult,
    FrameCamera,
    build_dense,
    iter_frames,
    lift_depth,
    sample_spacing,
    undistort_simple_radial,
)
from merg3r_flow.export.inputs import (
    BundleAdjusted,
    KeptObservations,
    RefinedCameras,
    RefinedPoints,
    check_sizes,
    image_names,
    read_bundle,
    read_catalogue,
)
from merg3r_flow.export.voxel import DenseCloud, VoxelAccumulator, auto_voxel_size

__all__ = [
    "BundleAdjusted",
    "ColmapCamera",
    "DenseCloud",
    "DenseFrame",
    "DenseOptions",
    "DenseResult",
    "FrameCamera",
    "KeptObservations",
    "ModelCounts",
    "RefinedCameras",
    "RefinedPoints",
    "VoxelAccumulator",
    "auto_voxel_size",
    "build_dense",
    "build_model",
    "check_sizes",
    "colmap_intrinsics",
    "group_cameras",
    "image_names",
    "iter_frames",
    "lift_depth",
    "read_bundle",
    "read_catalogue",
    "sample_spacing",
    "undistort_simple_radial",
    "write_model",
]
