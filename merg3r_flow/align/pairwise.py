"""One pair of overlapping subsets: frame check, robust fit, evidence choice, edge weight.

1. The shared frames are checked against each other (:func:`frame_consensus`): frames that are
   catastrophically wrong in either subset are left out of every estimate of the pair.
2. The dense IRLS fit on the kept frames' correspondences, trusted or not by :func:`choose`.
3. Evidence (``evidence``): ``dense`` uses the trusted dense fit, else the cameras (the
   original rule); ``cameras`` / ``hybrid`` force the shared cameras' transform
   (:func:`sim3_from_cameras`) / the cameras' rotation and centres with the depth maps' scale
   (:func:`sim3_hybrid`); ``held_out`` (default) scores every available candidate (the trusted
   dense fit, cameras, hybrid) by how well it transfers left-out shared cameras
   (:func:`held_out_score`) and keeps the best. With per-frame pose noise that is independent
   between subsets (the ``simulated`` backend) the lifted points inherit each frame's pose
   error times its depth, plus the depth noise, so the cameras usually win; with a predictor
   whose points and poses are consistent within a subset the dense fit can win.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.align.correspondences import (
    CorrespondenceOptions,
    Correspondences,
    shared_correspondences,
)
from merg3r_flow.align.fallback import Decision, DecisionOptions, choose, sim3_from_cameras
from merg3r_flow.align.frames import (
    FrameCheckOptions,
    FrameConsensus,
    frame_consensus,
    held_out_score,
    sim3_hybrid,
)
from merg3r_flow.align.irls import DegenerateAlignmentError, IrlsOptions, Sim3Fit, irls_sim3
from merg3r_flow.align.views import SubsetView
from merg3r_flow.geometry.sim3 import Sim3

PairMethod = Literal["dense", "cameras", "hybrid", "failed"]


class PairOptions(BaseModel):
    """Everything :func:`align_pair` needs."""

    model_config = ConfigDict(extra="forbid")

    correspondences: CorrespondenceOptions = Field(default_factory=CorrespondenceOptions)
    irls: IrlsOptions = Field(default_factory=IrlsOptions)
    decision: DecisionOptions = Field(default_factory=DecisionOptions)
    frames: FrameCheckOptions = Field(default_factory=FrameCheckOptions)
    evidence: Literal["held_out", "dense", "cameras", "hybrid"] = Field(
        "held_out",
        description="which estimate of a_from_b to use: the best by held-out shared cameras, "
        "the dense fit (cameras when untrusted), the cameras, or cameras + depth scale",
    )
    held_out_candidates: list[Literal["dense", "cameras", "hybrid"]] = Field(
        default_factory=lambda: ["dense", "cameras", "hybrid"],
        min_length=1,
        description="estimates the held-out check compares (dense only when trusted)",
    )
    held_out_folds: int = Field(
        10, ge=2, description="most folds of the held-out check (leave-one-frame-out below)"
    )
    held_out_scale: float = Field(
        0.05,
        gt=0.0,
        description="held-out error (relative to the subset's extent) at which the weight of "
        "an edge chosen by the held-out check halves: weight n_kept / (1 + (error / "
        "held_out_scale)^2), so a pair whose best estimate still moves left-out shared cameras "
        "far (a few shared frames, some wrong) hardly counts where other edges say otherwise",
    )
    camera_edge_factor: float = Field(
        0.25,
        gt=0.0,
        le=1.0,
        description="edge weight factor of a camera transform used as a fallback (not chosen "
        "by the held-out check)",
    )


@dataclass(frozen=True)
class PairAlignment:
    """``a_from_b`` for two subsets, with its statistics.

    Attributes:
        subset_a, subset_b: subset ids (``x_a = a_from_b(x_b)``).
        a_from_b: the Sim(3), ``None`` when ``method == "failed"``.
        method: ``dense`` (IRLS on correspondences), ``cameras`` (shared cameras), ``hybrid``
            (cameras' rotation and centres, depth scale) or ``failed``.
        reason: why this estimate (held-out scores, rejected frames, why the dense fit was not
            trusted); '' for a dense fit used without comparison.
        n_shared: shared registered images.
        n_candidates: correspondences valid on both sides; n_points: kept after the threshold
            (all shared frames).
        fit: the dense fit of the kept frames when computed.
        weight: pose-graph edge weight: ``n_kept * inlier_fraction`` for a dense fit,
            ``n_kept / (1 + (e / held_out_scale)^2)`` for an estimate chosen by the held-out
            check with held-out error ``e``,
            ``camera_edge_factor * n_kept`` for a camera fallback, 0 when failed.
        scale_a, scale_b: characteristic lengths (median shared depth) of each subset, units of
            that subset; ``None`` without correspondences.
        consensus: the frame check of the shared frames.
        shared_image_ids: [S] the shared images.
        rejected_image_ids: [R] shared images left out as inconsistent.
        scores: held-out score per candidate method (empty unless ``held_out`` compared).
    """

    subset_a: int
    subset_b: int
    a_from_b: Sim3 | None
    method: PairMethod
    reason: str
    n_shared: int
    n_candidates: int
    n_points: int
    fit: Sim3Fit | None
    weight: float
    scale_a: float | None
    scale_b: float | None
    consensus: FrameConsensus | None = None
    shared_image_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rejected_image_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    scores: dict[str, float] = field(default_factory=dict)

    @property
    def kept_image_ids(self) -> np.ndarray:
        """[K] shared images the estimate used (not rejected by the frame check)."""
        return np.setdiff1d(self.shared_image_ids, self.rejected_image_ids)


def align_pair(a: SubsetView, b: SubsetView, options: PairOptions | None = None) -> PairAlignment:
    """``a_from_b`` from the images ``a`` and ``b`` share (module docstring)."""
    opts = options or PairOptions()
    corr = shared_correspondences(a, b, opts.correspondences)
    return align_correspondences(corr, opts)


def _dense_fit(corr: Correspondences, opts: PairOptions, initial: Sim3 | None = None):
    if corr.n_points < max(3, opts.decision.min_points if initial is None else 3):
        return None, f"{corr.n_points} correspondences"
    try:
        fit = irls_sim3(
            corr.points_b,
            corr.points_a,
            corr.weights,
            opts.irls,
            scale=corr.depth_scale_a,
            point_scale=corr.depth_a,  # relative residuals, in the destination's depth
            initial=initial,
        )
    except DegenerateAlignmentError as exc:
        return None, str(exc)
    return fit, ""


def align_correspondences(
    corr: Correspondences, options: PairOptions | None = None
) -> PairAlignment:
    """:func:`align_pair` from already built correspondences."""
    opts = options or PairOptions()
    consensus = frame_consensus(corr, opts.frames)
    kept = corr.restrict(consensus.inliers) if not np.all(consensus.inliers) else corr
    rejected = corr.shared_image_ids[~consensus.inliers]
    notes = []
    if rejected.size:
        notes.append(
            f"shared frames {rejected.tolist()} disagree between the two subsets and were left out"
        )
    fit, error = _dense_fit(kept, opts)
    decision: Decision = choose(fit, kept, opts.decision, fit_error=error)
    n_kept = kept.n_shared
    scores: dict[str, float] = {}
    compared = False  # chosen by the held-out check
    method: PairMethod = decision.method
    sim = decision.sim3
    if decision.reason:
        notes.append(decision.reason)
    if opts.evidence in ("cameras", "hybrid"):
        forced = (
            sim3_from_cameras(
                kept.cam_from_world_a, kept.cam_from_world_b, depth_ratio=kept.depth_ratio
            )
            if opts.evidence == "cameras"
            else sim3_hybrid(kept)
        )
        if forced is not None:
            method, sim = opts.evidence, forced
            notes.append(f"aligned by the shared {opts.evidence} (align.pair.evidence)")
    elif opts.evidence == "held_out" and n_kept >= 3:
        candidates = {
            "cameras": lambda c: sim3_from_cameras(
                c.cam_from_world_a, c.cam_from_world_b, depth_ratio=c.depth_ratio
            ),
            "hybrid": sim3_hybrid,
        }
        if decision.method == "dense" and fit is not None:
            start = fit.sim3

            def dense(c: Correspondences) -> Sim3 | None:
                f, _ = _dense_fit(c, opts, initial=start)
                return None if f is None else f.sim3

            candidates = {"dense": dense, **candidates}
        candidates = {k: v for k, v in candidates.items() if k in opts.held_out_candidates}
        folds = opts.held_out_folds
        scores = {k: held_out_score(kept, est, folds) for k, est in candidates.items()}
        best = min(scores, key=lambda k: (scores[k], k != "dense")) if scores else ""
        if scores and np.isfinite(scores[best]):
            full = fit.sim3 if best == "dense" and fit is not None else candidates[best](kept)
            if full is not None:
                method, sim, compared = best, full, True  # type: ignore[assignment]
                tried = ", ".join(
                    f"{k} {v:.4f}" if np.isfinite(v) else f"{k} not possible"
                    for k, v in scores.items()
                )
                notes.append(
                    f"chose '{best}': it moves left-out shared cameras least (error relative "
                    f"to the subset's extent: {tried})"
                )
    if compared:
        weight = n_kept / (1.0 + (scores[method] / opts.held_out_scale) ** 2)
    elif method == "dense" and fit is not None:
        weight = n_kept * fit.inlier_fraction
    elif method in ("cameras", "hybrid"):
        weight = opts.camera_edge_factor * n_kept
    else:
        weight = 0.0
    return PairAlignment(
        subset_a=corr.subset_a,
        subset_b=corr.subset_b,
        a_from_b=sim,
        method=method,
        reason="; ".join(notes),
        n_shared=corr.n_shared,
        n_candidates=corr.n_candidates,
        n_points=corr.n_points,
        fit=fit,
        weight=float(weight),
        scale_a=corr.depth_scale_a,
        scale_b=corr.depth_scale_b,
        consensus=consensus,
        rejected_image_ids=rejected.astype(np.int64),
        scores=scores,
        shared_image_ids=corr.shared_image_ids.astype(np.int64),
    )
