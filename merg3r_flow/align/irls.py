"""Robust Sim(3) between two 3D point sets: IRLS on a Huber loss with a scale-aware threshold.

Minimises ``sum_i c_i rho_delta(|dst_i - (s R src_i + t)|)`` (Huber ``rho``) by iteratively
reweighted least squares: each iteration solves a weighted Umeyama with weights
``c_i rho'(r_i) / r_i = c_i min(1, delta / r_i)`` and iterates until the transform stops
changing (relative change below ``tol``) or ``max_iter``.

Scale-aware threshold: subsets have arbitrary units, so ``delta = huber_rel * scale`` where
``scale`` is given by the caller (e.g. the median depth of the shared frames in the destination
subset) or, by default, the weighted median distance of the destination points to their
coordinate-wise weighted median (a robust radius of the destination cloud).

Robust initialisation (Huber alone has a bounded but non-zero pull from gross outliers and can
start far away after a plain least-squares fit): the better, by trimmed cost, of (1) the
least-trimmed-squares C-steps started from the weighted Umeyama fit and (2) the same C-steps
started from the least-median-of-squares best of ``init_samples`` deterministic minimal
3-point fits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.geometry.rotations import rotation_angle
from merg3r_flow.geometry.sim3 import Sim3, umeyama


class DegenerateAlignmentError(ValueError):
    """The correspondences cannot determine a Sim(3) (too few, coincident or collinear)."""


class IrlsOptions(BaseModel):
    """Options of :func:`irls_sim3`."""

    model_config = ConfigDict(extra="forbid")

    huber_rel: float = Field(
        0.02, gt=0.0, description="Huber threshold as a fraction of the destination scale"
    )
    max_iter: int = Field(100, ge=1, description="most IRLS iterations")
    tol: float = Field(1e-10, gt=0.0, description="stop when the relative transform change < tol")
    with_scale: bool = True
    robust_init: bool = Field(True, description="LTS / LMedS initialisation (see module)")
    init_samples: int = Field(64, ge=0, description="minimal 3-point samples for LMedS")
    trim_fraction: float = Field(
        0.5, gt=0.0, le=1.0, description="fraction of points the LTS C-steps keep"
    )
    max_score_points: int = Field(4096, ge=16, description="points used to score samples")
    seed: int = 0
    collinear_tol: float = Field(
        1e-6, gt=0.0, description="degenerate when the 2nd / 1st principal spread is below this"
    )


@dataclass(frozen=True)
class Sim3Fit:
    """A robust Sim(3) fit ``dst ≈ s R src + t``.

    Attributes:
        s, R, t: scale, [3, 3] rotation, [3] translation (destination units).
        iterations: IRLS iterations run.
        converged: the relative change fell below ``tol`` before ``max_iter``.
        inlier_fraction: fraction of the positive-weight pairs with residual <= ``huber_delta``.
        median_residual: median residual of those pairs (destination units).
        huber_delta: the Huber threshold used (destination units).
        scale: the destination scale ``huber_delta`` was derived from.
        n_points: number of positive-weight pairs.
        cost: final ``sum_i c_i rho(r_i)`` (weights normalised to sum 1).
    """

    s: float
    R: np.ndarray
    t: np.ndarray
    iterations: int
    converged: bool
    inlier_fraction: float
    median_residual: float
    huber_delta: float
    scale: float
    n_points: int
    cost: float

    @property
    def sim3(self) -> Sim3:
        """``(s, R, t)``."""
        return self.s, self.R, self.t


def degeneracy(points: np.ndarray, weights: np.ndarray | None = None, tol: float = 1e-6) -> str:
    """Why ``points`` [N, 3] (with weights [N]) cannot fix a Sim(3); ``""`` when they can.

    Needs at least 3 positive-weight points that are not collinear: the second principal
    standard deviation must exceed ``tol`` times the first.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape[0] != p.shape[0]:
        raise ValueError(f"degeneracy: {p.shape[0]} points but {w.shape[0]} weights")
    good = (w > 0) & np.all(np.isfinite(p), axis=1) & np.isfinite(w)
    if int(good.sum()) < 3:
        return f"{int(good.sum())} usable points (need at least 3)"
    p, w = p[good], w[good] / w[good].sum()
    x = p - w @ p
    sv = np.sqrt(np.maximum(np.linalg.eigvalsh((x * w[:, None]).T @ x)[::-1], 0.0))
    if sv[0] <= 0:
        return "all points coincide"
    if sv[1] <= tol * sv[0]:
        return "points are collinear"
    return ""


def robust_scale(points: np.ndarray, weights: np.ndarray) -> float:
    """Weighted median distance of ``points`` [N, 3] to their coordinate-wise weighted median."""
    center = np.array([_weighted_median(points[:, k], weights) for k in range(3)])
    return _weighted_median(np.linalg.norm(points - center, axis=1), weights)


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _residuals(sim: Sim3, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    s, R, t = sim
    return np.linalg.norm(dst - (s * src @ R.T + t), axis=1)


def _change(a: Sim3, b: Sim3, scale: float) -> float:
    return float(
        abs(np.log(b[0] / a[0]))
        + rotation_angle(a[1].T @ b[1])
        + np.linalg.norm(b[2] - a[2]) / scale
    )


def _c_steps(
    sim: Sim3, src: np.ndarray, dst: np.ndarray, w: np.ndarray, keep: int, with_scale: bool
) -> tuple[Sim3, float]:
    """LTS concentration steps: refit on the ``keep`` smallest residuals until stable."""
    chosen: np.ndarray | None = None
    cost = np.inf
    for _ in range(30):
        r = _residuals(sim, src, dst)
        idx = np.sort(np.argpartition(r, keep - 1)[:keep])
        cost = float(np.sum(w[idx] * r[idx] ** 2))
        if chosen is not None and np.array_equal(idx, chosen):
            break
        chosen = idx
        try:
            sim = umeyama(src[idx], dst[idx], w[idx], with_scale=with_scale)
        except ValueError:
            break
    return sim, cost


def _initialise(src: np.ndarray, dst: np.ndarray, w: np.ndarray, opts: IrlsOptions) -> Sim3:
    sim0 = umeyama(src, dst, w, with_scale=opts.with_scale)
    if not opts.robust_init:
        return sim0
    n = src.shape[0]
    keep = max(3, int(np.ceil(opts.trim_fraction * n)))
    best, best_cost = _c_steps(sim0, src, dst, w, keep, opts.with_scale)
    if opts.init_samples == 0 or n <= 3:
        return best
    rng = np.random.default_rng(opts.seed)
    score_idx = (
        np.arange(n) if n <= opts.max_score_points else rng.choice(n, opts.max_score_points, False)
    )
    ss, sd = src[score_idx], dst[score_idx]
    cand: Sim3 | None = None
    cand_score = np.inf
    for _ in range(opts.init_samples):
        idx = rng.choice(n, 3, replace=False)
        if degeneracy(src[idx], tol=1e-3) or degeneracy(dst[idx], tol=1e-3):
            continue
        try:
            sim = umeyama(src[idx], dst[idx], with_scale=opts.with_scale)
        except ValueError:
            continue
        score = float(np.median(_residuals(sim, ss, sd)))
        if score < cand_score:
            cand, cand_score = sim, score
    if cand is not None:
        sim, cost = _c_steps(cand, src, dst, w, keep, opts.with_scale)
        if cost < best_cost:
            best = sim
    return best


def irls_sim3(
    src: np.ndarray,
    dst: np.ndarray,
    weights: np.ndarray | None = None,
    options: IrlsOptions | None = None,
    *,
    scale: float | None = None,
) -> Sim3Fit:
    """Robust ``dst ≈ s R src + t`` (see the module docstring).

    Args:
        src: [N, 3] source points (e.g. subset b's frame).
        dst: [N, 3] destination points (e.g. subset a's frame).
        weights: [N] non-negative confidences ``c_i`` (uniform when ``None``).
        options: IRLS options.
        scale: characteristic length of the destination (its units); the Huber threshold is
            ``huber_rel * scale``. Default: :func:`robust_scale` of ``dst``.

    Raises:
        DegenerateAlignmentError: fewer than 3 usable points, or ``src`` or ``dst`` collinear.
        ValueError: shapes disagree, or weights are negative or not finite.
    """
    opts = options or IrlsOptions()
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(
            f"irls_sim3: src and dst must both be [N, 3], got {src.shape}, {dst.shape}"
        )
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape != (len(src),):
        raise ValueError(f"irls_sim3: weights must be [{len(src)}], got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("irls_sim3: weights must be finite and non-negative")
    finite = np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1)
    use = finite & (w > 0)
    src, dst, w = src[use], dst[use], w[use]
    for name, pts in (("source", src), ("destination", dst)):
        reason = degeneracy(pts, w, opts.collinear_tol)
        if reason:
            raise DegenerateAlignmentError(f"{name} correspondences: {reason}")
    w = w / w.sum()
    ref_scale = float(scale) if scale is not None else robust_scale(dst, w)
    if not np.isfinite(ref_scale) or ref_scale <= 0:
        ref_scale = float(np.sqrt(w @ np.sum((dst - w @ dst) ** 2, axis=1)))
    delta = opts.huber_rel * ref_scale

    def cost_of(r: np.ndarray) -> float:
        rho = np.where(r <= delta, 0.5 * r * r, delta * (r - 0.5 * delta))
        return float(w @ rho)

    sim = _initialise(src, dst, w, opts)
    r = _residuals(sim, src, dst)
    cost = cost_of(r)
    converged = False
    it = 0
    for it in range(1, opts.max_iter + 1):  # noqa: B007
        wi = w * np.minimum(1.0, delta / np.maximum(r, 1e-300))
        try:
            new = umeyama(src, dst, wi, with_scale=opts.with_scale)
        except ValueError:
            converged = True  # the weights left too few points: keep the last transform
            break
        r_new = _residuals(new, src, dst)
        cost_new = cost_of(r_new)
        step = _change(sim, new, ref_scale)
        if step >= opts.tol and cost_new > cost + 1e-12 * abs(cost):
            # an IRLS (majorise-minimise) step cannot raise the cost beyond round-off: stationary
            converged = True
            break
        sim, r, cost = new, r_new, cost_new
        if step < opts.tol:
            converged = True
            break
    inlier = r <= delta
    s, R, t = sim
    return Sim3Fit(
        s=float(s),
        R=np.asarray(R),
        t=np.asarray(t),
        iterations=it,
        converged=converged,
        inlier_fraction=float(inlier.mean()),
        median_residual=float(np.median(r)),
        huber_delta=float(delta),
        scale=ref_scale,
        n_points=len(src),
        cost=cost,
    )
