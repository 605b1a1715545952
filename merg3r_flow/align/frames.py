"""Per-frame consistency of the frames two subsets share (before any fit), and held-out scores.

Every shared frame ``k`` is, on its own, a full estimate of ``a_from_b``: its two poses give
the rotation ``R_k = R_a,k^T R_b,k``, its depth maps the scale ``s_k`` (median ``z_a / z_b`` of
its pixels) and its centres the translation ``t_k = C_a,k - s_k R_k C_b,k``. A frame that is
catastrophically wrong in either subset gives an estimate far from the others', so the frames
are checked against each other first (RANSAC over frames, every frame a hypothesis): frame
``j`` agrees with hypothesis ``k`` when

- the rotation angle of ``R_k^T R_j`` is at most ``rotation_tol_deg``, and
- the centre transfer error ``|s_k R_k C_b,j + t_k - C_a,j|`` is at most
  ``centre_tol_rel * L + lever_tol_rel * |C_a,j - C_a,k|`` (``L`` a characteristic length of
  subset a, e.g. its median shared depth; the second term allows the lever arm of the
  hypothesis' own rotation and scale errors).

The largest agreeing set wins (ties: the smaller summed normalised error). The frames outside
it are not used by any estimate of the pair.

Held-out score of an estimator (used to choose between the dense fit and the cameras): leave
each kept frame out in turn, estimate from the others, and measure how well the estimate
transfers the left-out frame: ``e_k^2 = |T(C_b,k) - C_a,k|^2 + (L_e theta_k)^2 + (L_e log(s /
s_k))^2`` with ``theta_k`` the rotation error (rad), ``s_k`` the left-out frame's own depth
ratio (an independent scale measurement; the term is dropped where it is unknown) and
``L_e`` the lever arm over which the transform's rotation and scale errors reach the rest of
subset a (``extent_a``, at least the RMS spread of the kept centres). The scale term matters:
with the shared frames close together (sliding windows) a wrong scale barely moves the
left-out centres, yet it drifts the whole chain (baseline-derived camera scales are far off on
long sliding-window chains; see BENCHMARKS.md, Alignment end to end). The score is
``sqrt(mean_k e_k^2) / L``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.align.correspondences import Correspondences
from merg3r_flow.align.views import camera_centers
from merg3r_flow.geometry.rotations import project_to_rotation, relative_rotation_angle
from merg3r_flow.geometry.sim3 import Sim3


class FrameCheckOptions(BaseModel):
    """Options of :func:`frame_consensus`."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="check the shared frames against each other")
    rotation_tol_deg: float = Field(
        10.0, gt=0.0, description="largest rotation disagreement of two agreeing frames"
    )
    centre_tol_rel: float = Field(
        0.25, gt=0.0, description="centre transfer tolerance, fraction of subset a's length"
    )
    lever_tol_rel: float = Field(
        0.1,
        ge=0.0,
        description="extra tolerance per unit distance between the two frames (lever arm of "
        "the hypothesis' rotation and scale errors)",
    )


@dataclass(frozen=True)
class FrameConsensus:
    """Which shared frames agree.

    Attributes:
        inliers: [S] bool, the frames of the largest agreeing set (all True when unchecked).
        checked: whether the check could decide (False: fewer than 3 frames with a usable
            hypothesis, or no two frames agree; then every frame is kept).
        rotation_error_deg: [S] rotation disagreement of each frame with the winning hypothesis
            (NaN when unchecked).
        centre_error_rel: [S] centre transfer error / subset a's length (NaN when unchecked).
    """

    inliers: np.ndarray
    checked: bool
    rotation_error_deg: np.ndarray
    centre_error_rel: np.ndarray

    @property
    def rejected(self) -> np.ndarray:
        """[R] indices of the rejected frames (into the shared frames)."""
        return np.flatnonzero(~self.inliers)


def length_of(corr: Correspondences) -> float:
    """Characteristic length of subset a (its units): the median shared depth, else the RMS
    spread of the shared centres, else 1."""
    d = corr.depth_scale_a
    if d is not None and np.isfinite(d) and d > 0:
        return float(d)
    Ca = corr.centers_a()
    Ca = Ca[np.all(np.isfinite(Ca), axis=1)]
    if len(Ca) >= 2:
        spread = float(np.sqrt(np.mean(np.sum((Ca - Ca.mean(0)) ** 2, axis=1))))
        if spread > 0:
            return spread
    return 1.0


def per_frame_sim3(corr: Correspondences) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each shared frame's own ``a_from_b``: scales [S], rotations [S, 3, 3], translations [S, 3].

    Scale: the frame's depth ratio, else the pair's, else NaN (then the translation is NaN too).
    """
    Pa, Pb = corr.cam_from_world_a, corr.cam_from_world_b
    S = corr.n_shared
    R = np.transpose(Pa[:, :, :3], (0, 2, 1)) @ Pb[:, :, :3]
    fdr = corr.frame_depth_ratio
    s = np.full(S, np.nan) if fdr is None else np.asarray(fdr, np.float64).copy()
    fallback = corr.depth_ratio if corr.depth_ratio is not None else np.nan
    s = np.where(np.isfinite(s) & (s > 0), s, fallback)
    Ca, Cb = camera_centers(Pa), camera_centers(Pb)
    t = Ca - s[:, None] * np.einsum("kij,kj->ki", R, Cb)
    return s, R, t


def frame_consensus(
    corr: Correspondences, options: FrameCheckOptions | None = None
) -> FrameConsensus:
    """The largest set of mutually agreeing shared frames (module docstring)."""
    opts = options or FrameCheckOptions()
    S = corr.n_shared
    keep_all = FrameConsensus(np.ones(S, bool), False, np.full(S, np.nan), np.full(S, np.nan))
    if not opts.enabled or S < 3:
        return keep_all
    s, R, t = per_frame_sim3(corr)
    Ca, Cb = corr.centers_a(), corr.centers_b()
    usable = np.isfinite(s) & np.all(np.isfinite(t), axis=1) & np.all(np.isfinite(R), (1, 2))
    if int(usable.sum()) < 3:
        return keep_all
    L = length_of(corr)
    best: tuple[int, float, int] | None = None
    rot_best = cen_best = None
    for k in np.flatnonzero(usable).tolist():
        rot = np.degrees(relative_rotation_angle(R[k][None], R))
        moved = s[k] * Cb @ R[k].T + t[k]
        cen = np.linalg.norm(moved - Ca, axis=1)
        tol = opts.centre_tol_rel * L + opts.lever_tol_rel * np.linalg.norm(Ca - Ca[k], axis=1)
        agree = usable & (rot <= opts.rotation_tol_deg) & (cen <= tol)
        n = int(agree.sum())
        err = float(np.sum(rot[agree] / opts.rotation_tol_deg + cen[agree] / tol[agree]))
        if best is None or (n, -err) > (best[0], -best[1]):
            best, rot_best, cen_best = (n, err, k), rot, cen / L
            inl = agree
    assert best is not None and rot_best is not None and cen_best is not None
    if best[0] < 2:
        return keep_all
    return FrameConsensus(inl, True, rot_best, cen_best)


Estimator = Callable[[Correspondences], "Sim3 | None"]


def held_out_score(corr: Correspondences, estimator: Estimator, max_folds: int = 10) -> float:
    """Leave-frames-out camera transfer error of ``estimator`` (module docstring).

    With more than ``max_folds`` frames, frame ``k`` is left out in fold ``k % max_folds``
    (k-fold instead of leave-one-out). Returns ``inf`` when fewer than 3 frames or a fold
    cannot be estimated.
    """
    S = corr.n_shared
    if S < 3:
        return float("inf")
    Ca, Cb = corr.centers_a(), corr.centers_b()
    Ra = corr.cam_from_world_a[:, :, :3]
    Rb = corr.cam_from_world_b[:, :, :3]
    Lc = float(np.sqrt(np.mean(np.sum((Ca - Ca.mean(0)) ** 2, axis=1))))
    if corr.extent_a is not None and np.isfinite(corr.extent_a):
        Lc = max(Lc, float(corr.extent_a))
    ratios = corr.frame_depth_ratio
    L = length_of(corr)
    n_folds = min(S, max(2, int(max_folds)))
    fold = np.arange(S) % n_folds
    errs = np.zeros(S)
    for f in range(n_folds):
        out = fold == f
        sim = estimator(corr.restrict(~out))
        if sim is None:
            return float("inf")
        sc, Rot, tr = sim
        dc = np.linalg.norm(sc * Cb[out] @ Rot.T + tr - Ca[out], axis=1)
        # the left-out cameras' rotations in a, predicted from b: R_a = R_b Rot^T
        theta = relative_rotation_angle(Rb[out] @ Rot.T, Ra[out])
        errs[out] = dc * dc + (Lc * theta) ** 2
        if ratios is not None:
            rk = ratios[out]
            ok = np.isfinite(rk) & (rk > 0)
            ls = np.zeros(rk.shape)
            ls[ok] = np.log(sc / rk[ok])
            errs[out] += (Lc * ls) ** 2
    score = float(np.sqrt(np.mean(errs)) / L)
    return score if np.isfinite(score) else float("inf")


def sim3_hybrid(corr: Correspondences, iterations: int = 5) -> Sim3 | None:
    """``a_from_b`` from the shared cameras' rotations and centres, with the depth maps' scale.

    Scale: ``depth_ratio`` (median ``z_a / z_b`` of the shared pixels: robust, and free of the
    centres' noise). Rotation and translation: the maximum-likelihood fit of both camera
    observations, ``C_a,k = s R C_b,k + t + n_c`` and ``R_k = R exp(n_theta)`` (``R_k = R_a,k^T
    R_b,k``) with isotropic Gaussian noises of variances ``sigma_c^2`` (per coordinate) and
    ``sigma_theta^2`` (per axis): ``R = proj(2 s / sigma_c^2 sum_k x_k y_k^T + 1 / sigma_theta^2
    sum_k R_k)`` with ``x, y`` the centred centres, ``t = mean(C_a) - s R mean(C_b)``, and the
    two variances re-estimated from the residuals, ``iterations`` times (so collinear centres,
    which leave a rotation unfixed, fall back on the orientations, and precise centres over a
    long baseline outweigh noisy orientations).

    Returns ``None`` without a finite positive depth ratio or without finite cameras.
    """
    ratio = corr.depth_ratio
    if ratio is None or not np.isfinite(ratio) or ratio <= 0:
        return None
    Pa, Pb = corr.cam_from_world_a, corr.cam_from_world_b
    finite = np.all(np.isfinite(Pa), axis=(1, 2)) & np.all(np.isfinite(Pb), axis=(1, 2))
    if not np.any(finite):
        return None
    Pa, Pb = Pa[finite], Pb[finite]
    s = float(ratio)
    Ca, Cb = camera_centers(Pa), camera_centers(Pb)
    Rk = np.transpose(Pa[:, :, :3], (0, 2, 1)) @ Pb[:, :, :3]
    n = len(Ca)
    x, y = Ca - Ca.mean(0), Cb - Cb.mean(0)
    cross = x.T @ y
    length = length_of(corr)
    R = project_to_rotation(Rk.sum(0))
    for _ in range(iterations if n >= 2 else 0):
        t = Ca.mean(0) - s * R @ Cb.mean(0)
        rc = Ca - (s * Cb @ R.T + t)
        theta = relative_rotation_angle(R[None], Rk)
        var_c = max(float(np.sum(rc**2)) / max(3 * n - 3, 1), (1e-9 * length) ** 2)
        var_t = max(float(np.sum(theta**2)) / (3 * n), 1e-18)
        R = project_to_rotation((2.0 * s / var_c) * cross + Rk.sum(0) / var_t)
    t = Ca.mean(0) - s * R @ Cb.mean(0)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None
    return s, R, t
