"""Robust Sim(3) between two 3D point sets: IRLS on a Huber loss with a scale-aware threshold.

Minimises ``sum_i c_i rho_delta(|dst_i - (s R src_i + t)|)`` (Huber ``rho``) by iteratively
reweighted least squares: each iteration solves a weighted Umeyama with weights
``c_i rho'(r_i) / r_i = c_i min(1, delta / r_i)`` and iterates until the transform stops
changing (relative change below ``tol``) or ``max_iter``.

Scale-aware threshold: subsets have arbitrary units, so ``delta = huber_rel * scale`` where
``scale`` is given by the caller (e.g. the median depth of the shared frames in the destination
subset) or, by default, the weighted median distance of the destination points to their
coordinate-wise weighted median (a robust radius of the destination cloud).

Gross outliers: the Huber loss is "skipped" beyond ``reject_rel`` (constant there, so those
points get zero IRLS weight); ``rho(sqrt(x))`` stays concave, so each IRLS step still cannot
raise the cost.

Per-point (relative) residuals: with ``point_scale`` [N] (e.g. each point's z-depth in the
destination subset) every residual is divided by its own length, ``u_i = r_i / point_scale_i``,
and the Huber threshold ``huber_rel`` and the inlier tolerance ``inlier_rel`` apply to ``u``
directly. Depth errors of a depth predictor (and the lever arm of a rotation error) grow with
depth, so relative residuals are homoscedastic where absolute ones are not, and they are
invariant to the subsets' arbitrary units. Without ``point_scale`` every point gets ``scale``.

Inliers: ``u_i <= inlier_rel`` (consistency of the fit, used by the dense-versus-cameras
decision). This tolerance is deliberately separate from, and larger than, the Huber threshold:
the Huber threshold should sit near the noise level (efficiency), whereas the inlier test must
accept all the points that are merely noisy (a few % of depth for a realistic predictor, both
subsets' errors combined) and reject the grossly wrong ones (tens of %).

Robust initialisation (Huber alone has a bounded but non-zero pull from gross outliers and can
start far away after a plain least-squares fit): the better, by MSAC cost (squared relative
residuals truncated at ``inlier_rel``), of (1) the least-trimmed-squares C-steps started from
the weighted Umeyama fit and (2) the best-scoring (same MSAC cost) of ``init_samples``
deterministic minimal 3-point fits, refined on its inliers.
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
    inlier_rel: float = Field(
        0.1,
        gt=0.0,
        description="inlier tolerance on the relative residual r_i / point_scale_i (see module)",
    )
    reject_rel: float = Field(
        0.3,
        ge=0.0,
        description="relative residuals beyond this get zero weight (skipped Huber: the loss "
        "is constant there); 0 disables. Plain Huber keeps a pull delta per gross outlier, "
        "which with a few wrong frames (40% of the points) drags the fit away from a correct "
        "start",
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
        inlier_fraction: fraction of the positive-weight pairs with relative residual
            ``r_i / point_scale_i <= inlier_rel``.
        median_residual: median residual of those pairs (destination units).
        median_relative_residual: median of ``r_i / point_scale_i``.
        inlier_rel: the inlier tolerance used (relative).
        inliers: [N_in] bool inlier mask over the INPUT pairs (False for dropped ones).
        huber_delta: the Huber threshold used (destination units).
        scale: the destination scale ``huber_delta`` was derived from.
        n_points: number of positive-weight pairs.
        cost: final ``scale^2 sum_i c_i rho(u_i)`` of the relative residuals ``u_i`` (weights
            normalised to sum 1; equals ``sum_i c_i rho_delta(r_i)`` without ``point_scale``).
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
    median_relative_residual: float = float("nan")
    inlier_rel: float = float("nan")
    inliers: np.ndarray | None = None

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
    sim: Sim3,
    src: np.ndarray,
    dst: np.ndarray,
    w: np.ndarray,
    keep: int,
    with_scale: bool,
    ps: np.ndarray,
) -> tuple[Sim3, float]:
    """LTS concentration steps: refit on the ``keep`` smallest relative residuals until stable."""
    chosen: np.ndarray | None = None
    cost = np.inf
    wr = w / ps**2
    for _ in range(30):
        r = _residuals(sim, src, dst) / ps
        idx = np.sort(np.argpartition(r, keep - 1)[:keep])
        cost = float(np.sum(w[idx] * r[idx] ** 2))
        if chosen is not None and np.array_equal(idx, chosen):
            break
        chosen = idx
        try:
            sim = umeyama(src[idx], dst[idx], wr[idx], with_scale=with_scale)
        except ValueError:
            break
    return sim, cost


def _consensus_cost(u: np.ndarray, w: np.ndarray, tol: float) -> float:
    """MSAC cost: ``sum_i w_i min(u_i, tol)^2`` (weights sum to 1)."""
    return float(w @ np.minimum(u, tol) ** 2)


def _consensus_refine(
    sim: Sim3, src: np.ndarray, dst: np.ndarray, w: np.ndarray, opts: IrlsOptions, ps: np.ndarray
) -> Sim3:
    """Refit on the points within ``inlier_rel`` of ``sim`` until the inlier set is stable."""
    wr = w / ps**2
    chosen: np.ndarray | None = None
    for _ in range(20):
        inl = _residuals(sim, src, dst) / ps <= opts.inlier_rel
        if int(inl.sum()) < 3 or (chosen is not None and np.array_equal(inl, chosen)):
            break
        chosen = inl
        try:
            sim = umeyama(src[inl], dst[inl], wr[inl], with_scale=opts.with_scale)
        except ValueError:
            break
    return sim


def _initialise(
    src: np.ndarray, dst: np.ndarray, w: np.ndarray, opts: IrlsOptions, ps: np.ndarray
) -> Sim3:
    """The better, by MSAC cost (truncated at ``inlier_rel``), of the LTS C-steps from the
    weighted Umeyama fit and the consensus-refined best of ``init_samples`` minimal fits.

    Consensus (inlier count) rather than the median of the residuals scores the minimal fits:
    the points of one catastrophically wrong frame are rigidly consistent among themselves, so
    with several bad frames the correct transform can be supported by fewer than half of the
    points while still being by far the largest consistent set (LMedS breaks down there)."""
    sim0 = umeyama(src, dst, w / ps**2, with_scale=opts.with_scale)
    if not opts.robust_init:
        return sim0
    n = src.shape[0]
    keep = max(3, int(np.ceil(opts.trim_fraction * n)))
    best, _ = _c_steps(sim0, src, dst, w, keep, opts.with_scale, ps)
    if opts.init_samples == 0 or n <= 3:
        return best
    tol = opts.inlier_rel
    best_cost = _consensus_cost(_residuals(best, src, dst) / ps, w, tol)
    rng = np.random.default_rng(opts.seed)
    score_idx = (
        np.arange(n) if n <= opts.max_score_points else rng.choice(n, opts.max_score_points, False)
    )
    ss, sd, sp, sw = src[score_idx], dst[score_idx], ps[score_idx], w[score_idx]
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
        score = _consensus_cost(_residuals(sim, ss, sd) / sp, sw, tol)
        if score < cand_score:
            cand, cand_score = sim, score
    if cand is not None:
        sim = _consensus_refine(cand, src, dst, w, opts, ps)
        cost = _consensus_cost(_residuals(sim, src, dst) / ps, w, tol)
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
    point_scale: np.ndarray | None = None,
    initial: Sim3 | None = None,
) -> Sim3Fit:
    """Robust ``dst ≈ s R src + t`` (see the module docstring).

    Args:
        src: [N, 3] source points (e.g. subset b's frame).
        dst: [N, 3] destination points (e.g. subset a's frame).
        weights: [N] non-negative confidences ``c_i`` (uniform when ``None``).
        options: IRLS options.
        scale: characteristic length of the destination (its units); the Huber threshold is
            ``huber_rel * scale``. Default: :func:`robust_scale` of ``dst``.
        point_scale: optional [N] positive per-point lengths (destination units, e.g. the
            z-depth of each point in the destination subset): residuals are then relative,
            ``r_i / point_scale_i`` (see the module docstring); points whose ``point_scale``
            is not finite and positive are dropped. Default: ``scale`` for every point.
        initial: start the IRLS here instead of the robust initialisation (e.g. a fit of
            nearly the same points, for leave-one-out refits).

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
    ps_in: np.ndarray | None = None
    if point_scale is not None:
        ps_in = np.asarray(point_scale, np.float64).reshape(-1)
        if ps_in.shape != (len(src),):
            raise ValueError(f"irls_sim3: point_scale must be [{len(src)}], got {ps_in.shape}")
        finite &= np.isfinite(ps_in) & (ps_in > 0)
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
    # per-point lengths; residuals u = r / ps are compared with thresholds relative to ps
    ps = np.full(len(src), ref_scale) if ps_in is None else ps_in[use]
    rel_delta = opts.huber_rel

    cut = opts.reject_rel if opts.reject_rel > 0 else np.inf

    def cost_of(u: np.ndarray) -> float:
        u = np.minimum(u, cut)  # skipped Huber: constant beyond the cut
        rho = np.where(u <= rel_delta, 0.5 * u * u, rel_delta * (u - 0.5 * rel_delta))
        return float(w @ rho) * ref_scale**2  # in destination units^2 as before

    sim = _initialise(src, dst, w, opts, ps) if initial is None else initial
    r = _residuals(sim, src, dst)
    cost = cost_of(r / ps)
    converged = False
    it = 0
    for it in range(1, opts.max_iter + 1):  # noqa: B007
        u = r / ps
        wi = (w / ps**2) * np.minimum(1.0, rel_delta / np.maximum(u, 1e-300)) * (u <= cut)
        try:
            new = umeyama(src, dst, wi, with_scale=opts.with_scale)
        except ValueError:
            converged = True  # the weights left too few points: keep the last transform
            break
        r_new = _residuals(new, src, dst)
        cost_new = cost_of(r_new / ps)
        step = _change(sim, new, ref_scale)
        if step >= opts.tol and cost_new > cost + 1e-12 * abs(cost):
            # an IRLS (majorise-minimise) step cannot raise the cost beyond round-off: stationary
            converged = True
            break
        sim, r, cost = new, r_new, cost_new
        if step < opts.tol:
            converged = True
            break
    u = r / ps
    inlier = u <= opts.inlier_rel
    mask = np.zeros(use.shape[0], bool)
    mask[np.flatnonzero(use)[inlier]] = True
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
        median_relative_residual=float(np.median(u)),
        inlier_rel=float(opts.inlier_rel),
        inliers=mask,
    )
