"""One pair of overlapping subsets: correspondences, robust fit, fallback, edge weight."""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.align.correspondences import (
    CorrespondenceOptions,
    Correspondences,
    shared_correspondences,
)
from merg3r_flow.align.fallback import Decision, DecisionOptions, Method, choose
from merg3r_flow.align.irls import DegenerateAlignmentError, IrlsOptions, Sim3Fit, irls_sim3
from merg3r_flow.align.views import SubsetView
from merg3r_flow.geometry.sim3 import Sim3


class PairOptions(BaseModel):
    """Everything :func:`align_pair` needs."""

    model_config = ConfigDict(extra="forbid")

    correspondences: CorrespondenceOptions = Field(default_factory=CorrespondenceOptions)
    irls: IrlsOptions = Field(default_factory=IrlsOptions)
    decision: DecisionOptions = Field(default_factory=DecisionOptions)
    camera_edge_factor: float = Field(
        0.25, gt=0.0, le=1.0, description="edge weight factor of a camera-fallback transform"
    )


@dataclass(frozen=True)
class PairAlignment:
    """``a_from_b`` for two subsets, with its statistics.

    Attributes:
        subset_a, subset_b: subset ids (``x_a = a_from_b(x_b)``).
        a_from_b: the Sim(3), ``None`` when ``method == "failed"``.
        method: ``dense`` (IRLS on correspondences), ``cameras`` (fallback) or ``failed``.
        reason: why the dense fit was not used ('' when it was).
        n_shared: shared registered images.
        n_candidates: correspondences valid on both sides; n_points: kept after the threshold.
        fit: the dense fit when computed (its inlier fraction, residuals, iterations).
        weight: pose-graph edge weight: ``n_shared * inlier_fraction`` for a dense fit,
            ``camera_edge_factor * n_shared`` for the fallback, 0 when failed.
        scale_a, scale_b: characteristic lengths (median shared depth) of each subset, units of
            that subset; ``None`` without correspondences.
    """

    subset_a: int
    subset_b: int
    a_from_b: Sim3 | None
    method: Method
    reason: str
    n_shared: int
    n_candidates: int
    n_points: int
    fit: Sim3Fit | None
    weight: float
    scale_a: float | None
    scale_b: float | None


def align_pair(a: SubsetView, b: SubsetView, options: PairOptions | None = None) -> PairAlignment:
    """``a_from_b`` from the images ``a`` and ``b`` share (dense, else the cameras)."""
    opts = options or PairOptions()
    corr = shared_correspondences(a, b, opts.correspondences)
    return align_correspondences(corr, opts)


def align_correspondences(
    corr: Correspondences, options: PairOptions | None = None
) -> PairAlignment:
    """:func:`align_pair` from already built correspondences."""
    opts = options or PairOptions()
    fit: Sim3Fit | None = None
    error = ""
    if corr.n_points >= max(3, opts.decision.min_points):
        try:
            fit = irls_sim3(
                corr.points_b,
                corr.points_a,
                corr.weights,
                opts.irls,
                scale=corr.depth_scale_a,
                point_scale=corr.depth_a,  # relative residuals, in the destination's depth
            )
        except DegenerateAlignmentError as exc:
            error = str(exc)
    decision: Decision = choose(fit, corr, opts.decision, fit_error=error)
    if decision.method == "dense" and fit is not None:
        weight = corr.n_shared * fit.inlier_fraction
    elif decision.method == "cameras":
        weight = opts.camera_edge_factor * corr.n_shared
    else:
        weight = 0.0
    return PairAlignment(
        subset_a=corr.subset_a,
        subset_b=corr.subset_b,
        a_from_b=decision.sim3,
        method=decision.method,
        reason=decision.reason,
        n_shared=corr.n_shared,
        n_candidates=corr.n_candidates,
        n_points=corr.n_points,
        fit=fit,
        weight=float(weight),
        scale_a=corr.depth_scale_a,
        scale_b=corr.depth_scale_b,
    )
