"""Align: bring every subset into one world frame (the engine behind ``merg3r align``).

Pipeline of pure functions: :func:`shared_correspondences` (dense 3D-3D pairs from shared
images) -> :func:`irls_sim3` (robust Sim(3)) -> :func:`choose` (fallback to the shared cameras)
-> :func:`solve_world_frames` (reference, chaining, robust pose graph) -> :func:`fuse_cameras`.
"""

from merg3r_flow.align.correspondences import (
    CorrespondenceOptions,
    Correspondences,
    shared_correspondences,
    shared_image_ids,
)
from merg3r_flow.align.fallback import Decision, DecisionOptions, choose, sim3_from_cameras
from merg3r_flow.align.fuse import (
    CameraEstimates,
    FusedCameras,
    FusionOptions,
    fuse_cameras,
    subset_cameras_to_world,
)
from merg3r_flow.align.graph import (
    Edge,
    PoseGraphOptions,
    PoseGraphResult,
    chain,
    connected_components,
    optimise_pose_graph,
    overlap_pairs,
    pick_reference,
    solve_world_frames,
    spanning_tree,
)
from merg3r_flow.align.irls import (
    DegenerateAlignmentError,
    IrlsOptions,
    Sim3Fit,
    degeneracy,
    irls_sim3,
)
from merg3r_flow.align.pairwise import PairAlignment, PairOptions, align_correspondences, align_pair
from merg3r_flow.align.views import SubsetView, frame_scores

__all__ = [
    "CameraEstimates",
    "CorrespondenceOptions",
    "Correspondences",
    "Decision",
    "DecisionOptions",
    "DegenerateAlignmentError",
    "Edge",
    "FusedCameras",
    "FusionOptions",
    "IrlsOptions",
    "PairAlignment",
    "PairOptions",
    "PoseGraphOptions",
    "PoseGraphResult",
    "Sim3Fit",
    "SubsetView",
    "align_correspondences",
    "align_pair",
    "chain",
    "choose",
    "connected_components",
    "degeneracy",
    "frame_scores",
    "fuse_cameras",
    "irls_sim3",
    "optimise_pose_graph",
    "overlap_pairs",
    "pick_reference",
    "shared_correspondences",
    "shared_image_ids",
    "sim3_from_cameras",
    "solve_world_frames",
    "spanning_tree",
    "subset_cameras_to_world",
]
