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
from merg3r_flow.align.frames import (
    FrameCheckOptions,
    FrameConsensus,
    frame_consensus,
    held_out_score,
    sim3_hybrid,
)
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
    optimise_centred,
    optimise_pose_graph,
    overlap_pairs,
    pick_reference,
    select_pairs,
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
    "FrameCheckOptions",
    "FrameConsensus",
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
    "frame_consensus",
    "frame_scores",
    "fuse_cameras",
    "held_out_score",
    "irls_sim3",
    "optimise_centred",
    "optimise_pose_graph",
    "overlap_pairs",
    "pick_reference",
    "select_pairs",
    "shared_correspondences",
    "shared_image_ids",
    "sim3_from_cameras",
    "sim3_hybrid",
    "solve_world_frames",
    "spanning_tree",
    "subset_cameras_to_world",
]
