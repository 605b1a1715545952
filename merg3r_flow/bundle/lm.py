"""Levenberg-Marquardt on the paper's objective: the confidence-weighted robust loss of
:mod:`merg3r_flow.bundle.losses` (and the focal prior), second order, in numpy.

Adam (:mod:`~merg3r_flow.bundle.adam`) minimises the same function by first-order steps; on
scenes whose start is far from the optimum it stops short of it (the camera and point updates
are strongly coupled and badly scaled), while COLMAP's Levenberg-Marquardt
(:mod:`~merg3r_flow.bundle.ceres`) converges but drops the confidence weights and the power
loss. This solver keeps the objective and takes Gauss-Newton steps:

- **Robust loss by iterative reweighting**: with ``s_o = |r_o|^2``, each iteration solves the
  weighted least-squares model ``sum_o w_o rho'(s_o) |r_o + J_o d|^2`` (the gradient of the
  objective is exact; the curvature of ``rho`` itself is left out, as in Ceres without the
  Triggs correction), then accepts the step only when the true objective drops.
- **Parameters** (the normalised frame of :class:`~merg3r_flow.bundle.problem.Normalisation`):
  per camera a left rotation increment ``R <- exp([w]_x) R`` (3) and its centre (3); per
  intrinsics group the log focal length (one scale of fx and fy; with ``square_pixels`` off
  one of each), the principal point (2, pixels) and ``k1`` (1), as the options refine them;
  per point its position (3).
- **Schur complement**: the points are eliminated (3x3 blocks) and the reduced camera system
  ``S = U + lambda D - W V^-1 W^T`` is assembled by one sparse block product (scipy BSR; its
  sparsity pattern is computed once per problem), then solved by dense Cholesky up to
  :data:`DENSE_MAX` unknowns, else by conjugate gradients preconditioned by the inverse blocks
  of ``S`` on each camera (pose, plus its own intrinsics when every camera has its own) and of
  the damped ``U`` on each shared intrinsics group. Memory: the Jacobians and per-observation
  blocks (about 2 KB per observation) plus ``S`` (its nonzeros: camera pairs that share a point).
- **Damping**: Marquardt's ``H + lambda diag(H)``, ``lambda`` adapted by the gain ratio
  (Nielsen's rule); the gauge (a Sim(3) of the whole scene) is fixed afterwards by the caller's
  re-anchoring, as for the other solvers.
- **Stopping**: after ``iterations`` accepted or rejected steps, when an accepted step lowers
  the objective by less than :data:`FUNCTION_TOLERANCE` of it, or when ``lambda`` exceeds
  :data:`MAX_DAMPING` (no step lowers the objective).

History: one row per iteration (row 0: the start), ``learning_rate`` holding ``lambda``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from merg3r_flow.bundle.adam import SolveOutput, trainable_groups
from merg3r_flow.bundle.losses import rho, rho_derivative
from merg3r_flow.bundle.options import BAOptions
from merg3r_flow.bundle.params import Observations
from merg3r_flow.bundle.problem import CameraState, Normalisation
from merg3r_flow.errors import InputError, option_hint
from merg3r_flow.geometry.rotations import so3_exp

#: stop when a step lowers the objective by less than this fraction of it.
FUNCTION_TOLERANCE = 1e-7
#: give up when the damping grows beyond this (no step lowers the objective).
MAX_DAMPING = 1e10
#: initial Marquardt damping.
INITIAL_DAMPING = 1e-2
#: the reduced camera system is solved densely (Cholesky) up to this many unknowns.
DENSE_MAX = 4000
#: beyond: conjugate gradients to this relative residual, at most this many iterations.
CG_TOLERANCE = 1e-2
CG_MAX_ITERATIONS = 500
#: smallest depth used in the projection (camera units), as the Adam solver's clamp.
Z_MIN = 1e-6


@dataclass
class _Values:
    """The current values, normalised frame.

    ``R`` [N, 3, 3], ``C`` [N, 3], ``X`` [P, 3]; ``log_f`` [G, 1 or 2] the log of the focal
    length(s) over the initial ones (so that unrefined focals stay exact); ``pp`` [G, 2]
    pixels; ``k1`` [G].
    """

    R: np.ndarray
    C: np.ndarray
    X: np.ndarray
    log_f: np.ndarray
    pp: np.ndarray
    k1: np.ndarray

    def copy(self) -> _Values:
        return _Values(*(a.copy() for a in (self.R, self.C, self.X, self.log_f, self.pp, self.k1)))


class _Problem:
    """Residuals, Jacobian blocks and the normal-equation products of one (sub)problem."""

    def __init__(
        self,
        state: CameraState,
        obs: Observations,
        options: BAOptions,
        refine: set[str],
        known_focal: np.ndarray | None,
    ) -> None:
        self.options = options
        self.radial = options.camera_model == "SIMPLE_RADIAL"
        self.norm = Normalisation.fit(state.centres(), state.points)
        self.group = state.group
        self.n, self.p, self.g = len(state.cam_from_world), len(state.points), state.num_groups
        # observations sorted by (camera, point): the camera-point blocks of the Schur
        # complement are then built in place (no sorted copy)
        order = np.lexsort((obs.point, obs.camera))
        self.cam, self.pt = obs.camera[order], obs.point[order]
        self.obs_group = state.group[self.cam]
        self.xy = obs.xy[order]
        self.weight = obs.weight[order] / obs.weight.sum()
        self.f0 = state.focal[:, :1].copy() if self.radial else state.focal.copy()
        # one focal scale of (fx, fy) per group, or one of each (PINHOLE without square pixels)
        self.tied = self.radial or options.square_pixels
        # which intrinsic columns are refined: focal (1 or 2), principal (2), k1 (1)
        nf = 1 if self.tied else 2
        cols = []
        if "focal" in refine:
            cols += [("f", a) for a in range(nf)]
        if "principal" in refine:
            cols += [("c", 0), ("c", 1)]
        if "distortion" in refine and self.radial:
            cols += [("k", 0)]
        self.intr_cols = cols
        self.k = len(cols)
        # every camera its own group: its intrinsics join its pose block in the preconditioner
        self.own_intrinsics = self.g == self.n and np.array_equal(self.group, np.arange(self.n))
        self.reducers = (
            _Reducer(self.cam, self.n), _Reducer(self.obs_group, self.g),
            _Reducer(self.pt, self.p),
        )  # fmt: skip
        self.patterns = (
            _BlockPattern(self.cam, self.pt, self.n, self.p),
            _BlockPattern(self.obs_group, self.pt, self.g, self.p),
            _BlockPattern(self.cam, self.obs_group, self.n, self.g),
        )  # fmt: skip
        self.prior = None
        if known_focal is not None and "focal" in refine:
            # [N, 1 or 2]; SIMPLE_RADIAL's known focal is sqrt(fx fy) on both axes
            self.prior = (np.log(known_focal)[:, : self.f0.shape[1]], options.prior_weight)
        self.values = _Values(
            R=state.cam_from_world[:, :, :3].copy(),
            C=self.norm.to_norm(state.centres()),
            X=self.norm.to_norm(state.points),
            log_f=np.zeros((self.g, nf)),
            pp=state.principal.copy(),
            k1=state.k1.copy() if self.radial else np.zeros(self.g),
        )

    # ------------------------------------------------------------------ evaluation

    def _camera_points(self, v: _Values) -> np.ndarray:
        """[M, 3] observed points in their cameras' frames."""
        d = v.X[self.pt] - v.C[self.cam]
        return np.einsum("mij,mj->mi", v.R[self.cam], d)

    def residuals(self, v: _Values) -> tuple[np.ndarray, np.ndarray]:
        """([M, 2] pixel residuals, [M, 3] camera points)."""
        xc = self._camera_points(v)
        z = np.maximum(xc[:, 2], Z_MIN)
        x, y = xc[:, 0] / z, xc[:, 1] / z
        if self.radial:
            dist = 1.0 + v.k1[self.obs_group] * (x * x + y * y)
            x, y = x * dist, y * dist
        f = (self.f0 * np.exp(v.log_f))[self.obs_group]
        pp = v.pp[self.obs_group]
        r = np.stack((f[:, 0] * x + pp[:, 0], f[:, -1] * y + pp[:, 1]), axis=1) - self.xy
        return r, xc

    def prior_value(self, v: _Values) -> float:
        if self.prior is None:
            return 0.0
        lf_known, weight = self.prior
        lf = (np.log(self.f0) + v.log_f)[self.group]
        return float(weight * np.mean((lf - lf_known) ** 2))

    def cost(self, v: _Values) -> tuple[float, np.ndarray]:
        """(objective, [M] squared errors)."""
        r, _ = self.residuals(v)
        s = np.sum(r * r, axis=1)
        return float(np.sum(self.weight * rho(s, self.options))) + self.prior_value(v), s

    # ------------------------------------------------------------------ linearisation

    def jacobians(self, v: _Values) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Residuals and Jacobian blocks at ``v``.

        Returns:
            ``(r [M, 2], J_pose [M, 2, 6], J_intr [M, 2, k], J_point [M, 2, 3])``: derivatives
            of each pixel residual by the rotation increment and centre of its camera, the
            refined intrinsics of its group and its point.
        """
        r, xc = self.residuals(v)
        z = np.maximum(xc[:, 2], Z_MIN)
        x, y = xc[:, 0] / z, xc[:, 1] / z
        m = len(x)
        # d(x, y) / d x_cam  [M, 2, 3]
        P = np.zeros((m, 2, 3))
        P[:, 0, 0] = P[:, 1, 1] = 1.0 / z
        P[:, 0, 2], P[:, 1, 2] = -x / z, -y / z
        f = (self.f0 * np.exp(v.log_f))[self.obs_group]
        fx, fy = f[:, 0], f[:, -1]
        if self.radial:
            k1 = v.k1[self.obs_group]
            n2 = x * x + y * y
            dist = 1.0 + k1 * n2
            D = np.empty((m, 2, 2))
            D[:, 0, 0] = dist + 2 * k1 * x * x
            D[:, 1, 1] = dist + 2 * k1 * y * y
            D[:, 0, 1] = D[:, 1, 0] = 2 * k1 * x * y
            P = np.einsum("mij,mjk->mik", D, P)
            xd, yd = x * dist, y * dist
        else:
            n2, xd, yd = None, x, y
        A = P * np.stack((fx, fy), axis=1)[:, :, None]  # d pixels / d x_cam  [M, 2, 3]
        R = v.R[self.cam]
        J_pose = np.empty((m, 2, 6))
        # x_cam = exp([w]_x) R (X - C): d/dw = -[x_cam]_x, d/dC = -R, d/dX = R
        sk = np.zeros((m, 3, 3))
        sk[:, 0, 1], sk[:, 0, 2], sk[:, 1, 2] = -xc[:, 2], xc[:, 1], -xc[:, 0]
        sk[:, 1, 0], sk[:, 2, 0], sk[:, 2, 1] = xc[:, 2], -xc[:, 1], xc[:, 0]
        J_pose[:, :, :3] = -np.einsum("mij,mjk->mik", A, sk)
        J_point = np.einsum("mij,mjk->mik", A, R)
        J_pose[:, :, 3:] = -J_point
        J_intr = np.zeros((m, 2, self.k))
        for j, (kind, axis) in enumerate(self.intr_cols):
            if kind == "f":
                if self.tied:
                    J_intr[:, 0, j], J_intr[:, 1, j] = fx * xd, fy * yd
                else:
                    J_intr[:, axis, j] = (fx * xd, fy * yd)[axis]
            elif kind == "c":
                J_intr[:, axis, j] = 1.0
            else:
                J_intr[:, 0, j], J_intr[:, 1, j] = fx * x * n2, fy * y * n2
        return r, J_pose, J_intr, J_point

    def step(self, v: _Values, d_pose: np.ndarray, d_intr: np.ndarray, d_pt: np.ndarray) -> _Values:
        """``v`` moved by the increments (pose [N, 6], intrinsics [G, k], points [P, 3])."""
        out = v.copy()
        out.R = np.einsum("nij,njk->nik", so3_exp(d_pose[:, :3]), v.R)
        out.C = v.C + d_pose[:, 3:]
        out.X = v.X + d_pt
        for j, (kind, axis) in enumerate(self.intr_cols):
            if kind == "f":
                out.log_f[:, axis] += d_intr[:, j]
            elif kind == "c":
                out.pp[:, axis] += d_intr[:, j]
            else:
                out.k1 += d_intr[:, j]
        return out

    def state(self, v: _Values, template: CameraState) -> CameraState:
        """The values in the world frame."""
        C = self.norm.to_world(v.C)
        t = -np.einsum("nij,nj->ni", v.R, C)
        f = self.f0 * np.exp(v.log_f)
        return CameraState(
            cam_from_world=np.concatenate([v.R, t[:, :, None]], axis=2),
            group=template.group.copy(),
            focal=np.repeat(f, 2, axis=1) if self.radial else f,
            principal=v.pp.copy(),
            k1=v.k1.copy() if self.radial else np.zeros(self.g),
            points=self.norm.to_world(v.X),
        )


def _invert_spd(blocks: np.ndarray) -> np.ndarray:
    """Inverses of SPD blocks [B, k, k] (a tiny ridge where one is singular)."""
    try:
        return np.linalg.inv(blocks)
    except np.linalg.LinAlgError:
        scale = np.maximum(np.abs(blocks).max(axis=(1, 2)), 1e-300)[:, None, None]
        return np.linalg.inv(blocks + 1e-12 * scale * np.eye(blocks.shape[-1]))


class _BlockPattern:
    """The sparsity of a block matrix with one block per observation at (row, col) [M] (blocks
    at the same position summed), sorted once; :meth:`matrix` fills it."""

    def __init__(self, row: np.ndarray, col: np.ndarray, n_rows: int, n_cols: int) -> None:
        self.order = np.lexsort((col, row))
        self.identity = bool(np.array_equal(self.order, np.arange(len(row))))
        r, c = row[self.order], col[self.order]
        first = np.r_[True, (r[1:] != r[:-1]) | (c[1:] != c[:-1])] if len(r) else r
        self.starts = np.flatnonzero(first)
        self.duplicates = len(self.starts) < len(r)
        self.cols = c[self.starts]
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(r[self.starts],
                                                                 minlength=n_rows))])  # fmt: skip
        self.shape = (n_rows, n_cols)

    def matrix(self, blocks: np.ndarray) -> Any:
        """A scipy BSR matrix of the per-observation blocks [M, a, b]."""
        import scipy.sparse as sp

        b = blocks if self.identity else blocks[self.order]
        if self.duplicates:
            b = np.add.reduceat(b, self.starts, axis=0) if len(b) else b
        a_, b_ = blocks.shape[1], blocks.shape[2]
        shape = (self.shape[0] * a_, self.shape[1] * b_)
        return sp.bsr_matrix((b, self.cols, self.indptr), shape=shape, blocksize=(a_, b_))


class _Reducer:
    """Sums of per-observation rows by camera, group or point: one sort, then ``reduceat``
    (``np.add.at`` is several times slower)."""

    def __init__(self, index: np.ndarray, size: int) -> None:
        self.size = size
        self.order = np.argsort(index, kind="stable")
        idx = index[self.order]
        self.starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]]) if len(idx) else idx
        self.rows = idx[self.starts]

    def __call__(self, blocks: np.ndarray) -> np.ndarray:
        """[size, ...] sums of ``blocks`` [M, ...]."""
        out = np.zeros((self.size, *blocks.shape[1:]))
        if len(self.order):
            out[self.rows] = np.add.reduceat(blocks[self.order], self.starts, axis=0)
        return out


def _gram(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A_m^T B_m`` for stacks [M, r, i] and [M, r, j]: [M, i, j]."""
    return np.matmul(np.swapaxes(A, 1, 2), B)


def _apply(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``A_m x_m`` for [M, i, j] and [M, j]: [M, i]."""
    return np.matmul(A, x[:, :, None])[:, :, 0]


class _Normal:
    """The weighted Gauss-Newton system of one linearisation.

    Unknowns, in this order: per camera ``q`` parameters (rotation increment, centre, and its
    group's ``k`` intrinsics when every camera has its own group: ``q = 6 + k``; else ``q = 6``),
    then ``k`` per shared intrinsics group, then 3 per point. ``H = [[U, W], [W^T, V]]`` and the
    gradient ``(g_c, g_p)``, all of half the objective; ``W`` is kept per observation as its
    camera block ``W_cam`` [M, q, 3] and group block ``W_grp`` [M, k, 3].
    """

    def __init__(self, prob: _Problem, v: _Values) -> None:
        r, J_pose, J_intr, J_point = prob.jacobians(v)
        s = np.sum(r * r, axis=1)
        omega = prob.weight * rho_derivative(s, prob.options)  # [M] IRLS weights
        n, k, g = prob.n, prob.k, prob.g
        self.prob = prob
        self.joint = prob.own_intrinsics or k == 0
        J_cam = np.concatenate([J_pose, J_intr], axis=2) if self.joint else J_pose
        J_grp = J_intr[:, :, :0] if self.joint else J_intr
        self.q, self.kg = J_cam.shape[2], J_grp.shape[2]
        self.size_c = n * self.q + g * self.kg
        w = omega[:, None, None]
        by_cam, by_grp, by_pt = prob.reducers
        Jc_w, Jg_w, Jp_w = J_cam * w, J_grp * w, J_point * w
        self.U_cam = by_cam(_gram(Jc_w, J_cam))
        self.U_grp = by_grp(_gram(Jg_w, J_grp))
        self.U_cg = _gram(Jc_w, J_grp)  # per observation
        self.W_cam = _gram(Jc_w, J_point)
        self.W_grp = _gram(Jg_w, J_point)
        self.V = by_pt(_gram(Jp_w, J_point))
        rr = r[:, :, None]
        self.g_cam = by_cam(_gram(Jc_w, rr)[:, :, 0])
        self.g_grp = by_grp(_gram(Jg_w, rr)[:, :, 0])
        self.g_p = by_pt(_gram(Jp_w, rr)[:, :, 0])
        if prob.prior is not None:
            # weight * mean (log f - log f_known)^2, halved like the data term
            lf_known, weight = prob.prior
            dev = (np.log(prob.f0) + v.log_f)[prob.group] - lf_known  # [N, 1 or 2]
            per_group = np.bincount(prob.group, minlength=g)
            for j, (kind, axis) in enumerate(prob.intr_cols):
                if kind != "f":
                    continue
                # a tied focal moves every column of dev, an untied one its own
                axes = list(range(dev.shape[1])) if prob.tied else [axis]
                total = weight * np.bincount(prob.group, dev[:, axes].sum(axis=1),
                                             minlength=g) / dev.size  # fmt: skip
                curv = weight * len(axes) * per_group / dev.size
                if self.joint:  # group == camera
                    self.g_cam[:, 6 + j] += total
                    self.U_cam[:, 6 + j, 6 + j] += curv
                else:
                    self.g_grp[:, j] += total
                    self.U_grp[:, j, j] += curv
        self.D_cam = np.maximum(np.einsum("nii->ni", self.U_cam), 1e-12)
        self.D_grp = np.maximum(np.einsum("gii->gi", self.U_grp), 1e-12)
        self.D_p = np.maximum(np.einsum("pii->pi", self.V), 1e-12)

    def _reduced(self, Vinv: np.ndarray, lam: float) -> Any:
        """``S = U + lam D - W V^-1 W^T`` as a dense array up to :data:`DENSE_MAX` unknowns,
        else a scipy CSR matrix; also the inverses of its diagonal camera blocks (and of the
        damped ``U`` blocks of shared groups), the preconditioner of conjugate gradients."""
        import scipy.sparse as sp

        prob = self.prob
        _n, g, _p, q, kg = prob.n, prob.g, prob.p, self.q, self.kg
        _cam, _grp, pt = prob.cam, prob.obs_group, prob.pt
        by_cam = prob.reducers[0]
        eye_q, eye_k = np.eye(q), np.eye(kg)
        A_cam = np.matmul(self.W_cam, Vinv[pt])  # W V^-1, per observation
        cam_pt, grp_pt, cam_grp = prob.patterns
        Ab, Wb = cam_pt.matrix(A_cam), cam_pt.matrix(self.W_cam)
        U_cam = self.U_cam + lam * self.D_cam[:, :, None] * eye_q
        S_cc = sp.block_diag(list(U_cam), format="csr") - (Ab @ Wb.T).tocsr()
        dense = self.size_c <= DENSE_MAX
        own = None if dense else U_cam - by_cam(np.matmul(A_cam, np.swapaxes(self.W_cam, 1, 2)))
        if kg:
            A_grp = np.matmul(self.W_grp, Vinv[pt])
            Agb, Wgb = grp_pt.matrix(A_grp), grp_pt.matrix(self.W_grp)
            U_grp = self.U_grp + lam * self.D_grp[:, :, None] * eye_k
            U_cg = cam_grp.matrix(self.U_cg).tocsr()
            S_cg = U_cg - (Ab @ Wgb.T).tocsr()
            S_gg = sp.block_diag(list(U_grp), format="csr") - (Agb @ Wgb.T).tocsr()
            S = sp.bmat([[S_cc, S_cg], [S_cg.T, S_gg]], format="csr")
        else:
            S, U_grp = S_cc, np.zeros((g, 0, 0))
        if dense:
            return S.toarray(), None
        return S, (_invert_spd(own), _invert_spd(U_grp))

    def gradient(self) -> np.ndarray:
        """``g_c`` [size_c] in the unknowns' order."""
        return np.concatenate([self.g_cam.ravel(), self.g_grp.ravel()])

    def solve(self, lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The damped Gauss-Newton step ``(d_c [size_c], d_p [P, 3])`` for damping ``lam``, and
        the damping diagonals ``lam D`` used (for the predicted decrease)."""
        prob = self.prob
        n, g, q, kg = prob.n, prob.g, self.q, self.kg
        Vinv = _invert_spd(self.V + lam * self.D_p[:, :, None] * np.eye(3))
        S, pre = self._reduced(Vinv, lam)
        # right side: -g_c + W V^-1 g_p, a sum over observations
        by_cam, by_grp, by_pt = prob.reducers
        y = _apply(Vinv, self.g_p)[prob.pt]
        b = -self.gradient() + np.concatenate([
            by_cam(_apply(self.W_cam, y)).ravel(), by_grp(_apply(self.W_grp, y)).ravel(),
        ])  # fmt: skip
        d_c = _solve_reduced(S, b, pre)
        # back-substitution: V d_p = -g_p - W^T d_c
        d_cam, d_grp = d_c[: n * q].reshape(n, q), d_c[n * q :].reshape(g, kg)
        t = _gram(self.W_cam, d_cam[prob.cam][:, :, None])[:, :, 0]
        t += _gram(self.W_grp, d_grp[prob.obs_group][:, :, None])[:, :, 0]
        d_p = -_apply(Vinv, self.g_p + by_pt(t))
        D_c = lam * np.concatenate([self.D_cam.ravel(), self.D_grp.ravel()])
        return d_c, d_p, D_c, lam * self.D_p

    def split(self, d_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The camera-part step as (pose [N, 6], intrinsics [G, k])."""
        prob = self.prob
        n, g, q = prob.n, prob.g, self.q
        d_cam = d_c[: n * q].reshape(n, q)
        if self.joint:
            return d_cam[:, :6], d_cam[:, 6:]
        return d_cam, d_c[n * q :].reshape(g, self.kg)

    def predicted(
        self, d_c: np.ndarray, d_p: np.ndarray, D_c: np.ndarray, D_p: np.ndarray
    ) -> float:
        """Decrease of the (halved) quadratic model: ``0.5 d^T (lam D d - g)``."""
        return 0.5 * float(
            np.dot(d_c, D_c * d_c - self.gradient()) + np.sum(d_p * (D_p * d_p - self.g_p))
        )


def _solve_reduced(S: Any, b: np.ndarray, pre: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """``S^-1 b`` for the SPD reduced camera system: dense Cholesky (``S`` an array), else
    conjugate gradients (``S`` sparse) preconditioned by the inverse blocks ``pre`` (per camera
    [N, q, q], per shared group [G, k, k])."""
    import scipy.linalg
    import scipy.sparse.linalg as spla

    if isinstance(S, np.ndarray):
        try:
            return scipy.linalg.cho_solve(scipy.linalg.cho_factor(S, check_finite=False), b)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(S, b, rcond=None)[0]
    assert pre is not None
    cam_inv, grp_inv = pre
    split = cam_inv.shape[0] * cam_inv.shape[1]

    def apply(y: np.ndarray) -> np.ndarray:
        a = np.einsum("nij,nj->ni", cam_inv, y[:split].reshape(cam_inv.shape[:2]))
        c = np.einsum("gij,gj->gi", grp_inv, y[split:].reshape(grp_inv.shape[:2]))
        return np.concatenate([a.ravel(), c.ravel()])

    x, _info = spla.cg(
        S, b, rtol=CG_TOLERANCE, maxiter=CG_MAX_ITERATIONS,
        M=spla.LinearOperator(S.shape, matvec=apply),
    )  # fmt: skip
    return x


def solve_lm(
    state: CameraState,
    obs: Observations,
    options: BAOptions,
    *,
    fixed_intrinsics: bool = False,
    known_focal: np.ndarray | None = None,
) -> SolveOutput:
    """Run Levenberg-Marquardt on a (sub)problem (see the module docstring).

    Args:
        state: the initial state; every camera and point must have observations.
        obs: the kept observations (weights: the track confidences, or 1).
        options: the objective, refinement flags and ``iterations`` (most LM iterations).
        fixed_intrinsics: no intrinsic parameter is refined (known intrinsics, mode fixed).
        known_focal: [N, 2] known (fx, fy) per camera for the log-focal prior, or None.

    Raises:
        InputError: the objective is not finite at the start.
    """
    refine = trainable_groups(options, fixed_intrinsics)
    prob = _Problem(state, obs, options, refine, known_focal)
    v = prob.values
    cost, s = prob.cost(v)
    if not math.isfinite(cost):
        raise InputError(
            "bundle adjustment: the objective is not finite at the start; pass "
            f"{option_hint('bundle-adjust', 'prefilter_px', 20)} or check the input tracks"
        )
    history: list[dict[str, Any]] = []

    def log(it: int, cost: float, s: np.ndarray, lam: float) -> None:
        e = np.sqrt(s)
        history.append({
            "iteration": it, "loss": cost, "learning_rate": lam,
            "mean_error": float(e.mean()), "median_error": float(np.median(e)),
        })  # fmt: skip

    from merg3r_flow.progress import progress_bar

    lam, nu = INITIAL_DAMPING, 2.0
    log(0, cost, s, lam)
    iterations, rejected, stop = 0, 0, "iterations"
    normal = None
    with progress_bar("bundle adjustment", options.max_iterations, "iterations") as update:
        while iterations < options.max_iterations:
            if normal is None:
                normal = _Normal(prob, v)
            iterations += 1
            d_c, d_p, D_c, D_p = normal.solve(lam)
            trial = prob.step(v, *normal.split(d_c), d_p)
            new_cost, new_s = prob.cost(trial)
            if math.isfinite(new_cost) and new_cost < cost:
                # the model is of half the objective (g and H both halved)
                gain = 0.5 * (cost - new_cost) / max(normal.predicted(d_c, d_p, D_c, D_p), 1e-300)
                decrease = (cost - new_cost) / max(abs(cost), 1e-300)
                v, cost, s = trial, new_cost, new_s
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
                nu, normal = 2.0, None
                log(iterations, cost, s, lam)
                update(iterations, options.max_iterations)
                if decrease < FUNCTION_TOLERANCE:
                    stop = "function tolerance"
                    break
            else:
                rejected += 1
                lam *= nu
                nu *= 2.0
                log(iterations, cost, s, lam)
                update(iterations, options.max_iterations)
                if lam > MAX_DAMPING:
                    stop = "no decrease"
                    break
    out = prob.state(v, state)
    for key in ("cam_from_world", "points", "focal", "principal", "k1"):
        if not np.all(np.isfinite(getattr(out, key))):
            raise InputError("bundle adjustment diverged (non-finite parameters)")
    return SolveOutput(
        state=out,
        history=history,
        iterations=iterations,
        device="cpu",
        info={
            "trainable": sorted(refine), "normalisation_scale": prob.norm.scale,
            "stop": stop, "damping": lam, "rejected_steps": rejected,
        },
    )  # fmt: skip
