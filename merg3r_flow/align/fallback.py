"""Sim(3) from the shared frames' cameras, and the dense-versus-cameras decision rule.

When the dense correspondences are too few or too inconsistent (sparse-depth backends, a failed
subset), the transform ``a_from_b`` is estimated from the cameras the two subsets share: the same
camera has ``R_a = R_b R^T`` and centre ``C_a = s R C_b + t`` in the two frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.align.correspondences import Correspondences
from merg3r_flow.align.irls import Sim3Fit
from merg3r_flow.align.views import camera_centers
from merg3r_flow.geometry.rotations import project_to_rotation
from merg3r_flow.geometry.sim3 import Sim3


def sim3_from_cameras(
    cam_from_world_a: np.ndarray,
    cam_from_world_b: np.ndarray,
    *,
    depth_ratio: float | None = None,
    min_baseline_rel: float = 1e-9,
) -> Sim3 | None:
    """``a_from_b`` from S cameras known in both frames; ``None`` when they cannot fix it.

    Rotation: chordal L2 mean (SVD projection of the sum) of the per-camera ``R_a^T R_b``.
    Scale: median over camera pairs of ``|C_a,i - C_a,j| / |C_b,i - C_b,j|`` (robust to one bad
    camera, always positive); with fewer than 2 separated centres, ``depth_ratio`` (median
    ``z_a / z_b`` of the shared pixels) when given, else ``None``. Translation: coordinate-wise
    median of ``C_a - s R C_b``.

    Args:
        cam_from_world_a: [S, 3, 4] poses in subset a's frame.
        cam_from_world_b: [S, 3, 4] the same cameras in subset b's frame.
        depth_ratio: optional scale from the depth maps (used only when the centres cannot fix
            the scale).
        min_baseline_rel: centres closer than this times their largest distance to the origin
            (or 1) count as coincident.

    Returns:
        ``(s, R, t)`` with ``x_a = s R x_b + t``, finite, or ``None`` (S == 0, non-finite input,
        or coincident centres without a usable ``depth_ratio``).
    """
    Pa = np.asarray(cam_from_world_a, np.float64).reshape(-1, 3, 4)
    Pb = np.asarray(cam_from_world_b, np.float64).reshape(-1, 3, 4)
    if Pa.shape != Pb.shape:
        raise ValueError(f"sim3_from_cameras: shapes differ, {Pa.shape} vs {Pb.shape}")
    finite = np.all(np.isfinite(Pa), axis=(1, 2)) & np.all(np.isfinite(Pb), axis=(1, 2))
    Pa, Pb = Pa[finite], Pb[finite]
    if Pa.shape[0] == 0:
        return None
    R = project_to_rotation(np.sum(np.transpose(Pa[:, :, :3], (0, 2, 1)) @ Pb[:, :, :3], axis=0))
    Ca, Cb = camera_centers(Pa), camera_centers(Pb)
    i, j = np.triu_indices(len(Ca), k=1)
    da = np.linalg.norm(Ca[i] - Ca[j], axis=1)
    db = np.linalg.norm(Cb[i] - Cb[j], axis=1)
    tol_a = min_baseline_rel * max(1.0, float(np.abs(Ca).max()))
    tol_b = min_baseline_rel * max(1.0, float(np.abs(Cb).max()))
    usable = (da > tol_a) & (db > tol_b)
    if np.any(usable):
        s = float(np.median(da[usable] / db[usable]))
    elif depth_ratio is not None and np.isfinite(depth_ratio) and depth_ratio > 0:
        s = float(depth_ratio)
    else:
        return None
    t = np.median(Ca - s * Cb @ R.T, axis=0)
    if not (np.isfinite(s) and s > 0 and np.all(np.isfinite(t))):
        return None
    return s, R, t


class DecisionOptions(BaseModel):
    """When the dense fit is trusted."""

    model_config = ConfigDict(extra="forbid")

    min_points: int = Field(
        30,
        ge=3,
        description="fewest kept correspondences for a dense fit (the 70th percentile on both "
        "sides keeps ~9% of the samples: ~130 at 160x120 with 5 shared frames)",
    )
    min_inliers: float = Field(
        0.3,
        ge=0.0,
        le=1.0,
        description="smallest inlier fraction (relative residual <= irls.inlier_rel) of a "
        "trusted dense fit",
    )
    min_inlier_frames: int = Field(
        2,
        ge=1,
        description="the inliers must come from at least this many shared frames (capped by "
        "the frames that have points): one frame's points are always consistent among "
        "themselves, even when its pose is catastrophically wrong",
    )


Method = Literal["dense", "cameras", "failed"]


@dataclass(frozen=True)
class Decision:
    """The chosen ``a_from_b``: ``sim3`` is ``None`` exactly when ``method == "failed"``."""

    sim3: Sim3 | None
    method: Method
    reason: str


def choose(
    fit: Sim3Fit | None,
    corr: Correspondences,
    options: DecisionOptions | None = None,
    *,
    fit_error: str = "",
) -> Decision:
    """Use the dense ``fit`` when trusted, else the cameras' :func:`sim3_from_cameras`.

    Args:
        fit: the dense IRLS fit, or ``None`` when it was not computed or failed.
        corr: the correspondences it came from (shared cameras for the fallback).
        options: thresholds.
        fit_error: why ``fit`` is ``None`` (used in the reason).

    Returns:
        The decision, with a one-line reason when it is not the dense fit.
    """
    opts = options or DecisionOptions()
    if fit is not None and corr.n_points >= opts.min_points:
        frames_ok, n_frames, need = True, 0, 0
        if fit.inliers is not None and fit.inliers.shape == corr.frame.shape:
            n_frames = int(np.unique(corr.frame[fit.inliers]).size)
            need = min(opts.min_inlier_frames, int(np.unique(corr.frame).size))
            frames_ok = n_frames >= need
        if fit.inlier_fraction >= opts.min_inliers and frames_ok:
            return Decision(fit.sim3, "dense", "")
        if not frames_ok:
            why = (
                f"the dense fit's inliers lie in {n_frames} shared frame(s), fewer than the "
                f"{need} it needs"
            )
        else:
            why = (
                f"only {fit.inlier_fraction:.0%} of the depth correspondences agree on one "
                f"transform (inlier fraction {fit.inlier_fraction:.2f} < {opts.min_inliers:.2f})"
            )
    elif corr.n_points < opts.min_points:
        why = (
            f"only {corr.n_points} depth correspondences between the shared frames, fewer than "
            f"the {opts.min_points} a dense fit needs (sparse depth, or too little overlap: a "
            "larger partition.overlap gives more shared frames)"
        )
    else:
        why = f"the dense fit failed: {fit_error or 'no fit'}"
    sim = sim3_from_cameras(
        corr.cam_from_world_a, corr.cam_from_world_b, depth_ratio=corr.depth_ratio
    )
    if sim is None:
        return Decision(
            None,
            "failed",
            f"{why}; the shared cameras cannot replace it ({corr.n_shared} shared frames)",
        )
    return Decision(sim, "cameras", f"{why}; aligned by the shared cameras instead")
