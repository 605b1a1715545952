"""Source views for multi-view stereo, chosen from the subset's own sparse reconstruction.

A reference frame's depth is estimated against a few source frames that see the same surface
from a useful baseline. The evidence is the sparse model: the points both frames observe, each
weighted by the triangulation angle it would give (too small an angle: depth is ill-posed; too
large: the views look at the surface too differently for patch correlation).

Shapes: ``T`` frames of one subset, ``P`` sparse points, ``M`` observations.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.align.views import camera_centers


def angle_weight(angle_deg: np.ndarray, min_deg: float, max_deg: float) -> np.ndarray:
    """Weight in [0, 1] of a triangulation angle for stereo: rises as ``(a / min_deg)^2`` up to
    ``min_deg``, is 1 up to ``max_deg`` and falls linearly to 0 at ``2 max_deg``."""
    a = np.asarray(angle_deg, np.float64)
    rise = np.minimum(a / min_deg, 1.0) ** 2
    fall = np.clip(2.0 - a / max_deg, 0.0, 1.0)
    return rise * fall


def view_scores(
    cam_from_world: np.ndarray,
    registered: np.ndarray,
    points: np.ndarray,
    obs_frame: np.ndarray,
    obs_point: np.ndarray,
    min_angle_deg: float = 3.0,
    max_angle_deg: float = 30.0,
) -> np.ndarray:
    """[T, T] stereo score of each (reference, source) pair: the sum over the sparse points both
    frames observe of :func:`angle_weight` of the angle between their viewing rays.

    Args:
        cam_from_world: [T, 3, 4] world-to-camera (unregistered rows are ignored).
        registered: [T] bool.
        points: [P, 3] sparse points (world).
        obs_frame: [M] frame of each observation; ``obs_point`` [M] its point row.
        min_angle_deg, max_angle_deg: see :func:`angle_weight`.

    Returns:
        ``scores`` [T, T] float64, symmetric, zero on the diagonal and for unregistered frames.
    """
    t = len(registered)
    scores = np.zeros((t, t))
    reg = np.asarray(registered, bool)
    if t == 0 or len(obs_frame) == 0:
        return scores
    centres = camera_centers(np.where(reg[:, None, None], cam_from_world, 0.0))
    observed = np.zeros((t, len(points)), bool)
    keep = reg[obs_frame]
    observed[obs_frame[keep], obs_point[keep]] = True
    for i in np.flatnonzero(reg):
        rows = np.flatnonzero(observed[i])
        if len(rows) == 0:
            continue
        X = points[rows]  # [n, 3]
        rays = X[None, :, :] - centres[:, None, :]  # [T, n, 3]
        rays /= np.maximum(np.linalg.norm(rays, axis=2, keepdims=True), 1e-12)
        cos = np.clip(np.einsum("tnk,nk->tn", rays, rays[i]), -1.0, 1.0)
        weight = angle_weight(np.degrees(np.arccos(cos)), min_angle_deg, max_angle_deg)
        scores[i] = np.sum(weight * observed[:, rows], axis=1)
    np.fill_diagonal(scores, 0.0)
    scores[~reg] = 0.0
    scores[:, ~reg] = 0.0
    return scores


def select_source_views(
    scores: np.ndarray, num_views: int, min_score: float = 1.0
) -> list[np.ndarray]:
    """Per reference frame, the ``num_views`` best-scoring source frames (int64, best first),
    only those scoring at least ``min_score`` (a frame may get fewer, or none)."""
    out: list[np.ndarray] = []
    for row in np.asarray(scores, np.float64):
        order = np.argsort(-row, kind="stable")[:num_views]
        out.append(order[row[order] >= min_score].astype(np.int64))
    return out
