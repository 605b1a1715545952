"""The subset graph: reference choice, chaining and a robust Sim(3) pose graph.

Nodes are subsets; an edge ``(a, b)`` carries a measured ``a_from_b`` (``x_a = a_from_b(x_b)``)
and a weight. The unknowns are ``world_from_subset`` per subset; the reference subset is the
world (identity). With a tree the transforms follow by chaining; with cycles they come from a
robust pose-graph optimisation so errors do not accumulate and a bad edge is down-weighted.

Pose-graph residual of an edge: ``E = inv(a_from_b) ∘ inv(W_a) ∘ W_b`` (identity when
consistent), as ``[rotvec(E) / sigma_rot, t(E) / (scale_b sigma_t), log s(E) / sigma_s]`` times
``sqrt(weight * robust_weight)``; ``t(E)`` is in subset b's units, so it is divided by b's
characteristic length ``scale_b``. The robust weight is Cauchy's ``1 / (1 + (|e| / c)^2)`` of
the edge's whitened residual norm (per-edge, not per-component, robustness), re-evaluated at
every Levenberg-Marquardt iteration.

Subset origins are arbitrary (a random gauge may put one several scene sizes away from its
cameras) and ``t(E)`` is measured at b's origin, where a rotation disagreement is multiplied by
that distance: :func:`optimise_centred` re-centres every subset on its cameras first (on the
simulated benchmark's 11-subset cyclic graph this took the pose graph from 3.2 to 0.42 sigma_t
of alignment error; the best spanning tree gives 0.53).

Optionally (``estimate_sigmas_rounds``) the configured sigmas only start the solve: with
enough redundant edges their levels are re-measured from the edge residuals (robustly, per
block) and the graph re-solved, since their *ratio* decides how a cycle's disagreement is
shared between rotation and translation. Before re-centring this took the simulated 17-subset
graph from 2.3 to 1.2 sigma_t; once centred it changes nothing there (0.86 vs 0.87), so it is
off by default.
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.geometry.rotations import skew, so3_exp, so3_log
from merg3r_flow.geometry.sim3 import Sim3, compose_sim3, identity_sim3, invert_sim3
from merg3r_flow.graphs import UnionFind, component_labels


@dataclass(frozen=True)
class Edge:
    """A measured ``a_from_b`` between subsets ``a`` and ``b``.

    ``scale_a``/``scale_b`` are characteristic lengths of each subset in its own units (e.g.
    the median depth of the shared frames); ``weight`` > 0.
    """

    a: int
    b: int
    a_from_b: Sim3
    weight: float = 1.0
    scale_a: float = 1.0
    scale_b: float = 1.0


def overlap_pairs(registered: Mapping[int, Iterable[int]]) -> list[tuple[int, int, int]]:
    """``(a, b, n_shared)`` with ``a < b`` for every pair of subsets sharing a registered image.

    Args:
        registered: subset id -> its registered image ids.
    """
    by_image: dict[int, list[int]] = defaultdict(list)
    for sid in sorted(registered):
        for img in set(int(i) for i in registered[sid]):
            by_image[img].append(int(sid))
    counts: dict[tuple[int, int], int] = defaultdict(int)
    for subs in by_image.values():
        for i in range(len(subs)):
            for j in range(i + 1, len(subs)):
                counts[(subs[i], subs[j])] += 1
    return sorted((a, b, n) for (a, b), n in counts.items())


def select_pairs(
    pairs: Sequence[tuple[int, int, int]], rule: Literal["all", "powers_of_two"]
) -> list[tuple[int, int, int]]:
    """The overlapping pairs ``(a, b, n_shared)`` (``a < b``) that ``align`` fits.

    ``all``: every pair. ``powers_of_two``: the pairs whose id difference ``b - a`` is 1, 2,
    4, 8, ... (consecutive subsets, and cycles of every length with a graph diameter of about
    log2 of the subset count: O(S log S) pairs where anchor frames make all S(S-1)/2 overlap),
    plus, wherever that leaves the graph in more components than all pairs give, the dropped
    pairs with the most shared images that join them (so nothing is disconnected by the rule).
    """
    pairs = sorted((int(a), int(b), int(n)) for a, b, n in pairs)
    if rule == "all" or not pairs:
        return pairs

    def power_of_two(d: int) -> bool:
        return d > 0 and d & (d - 1) == 0

    kept = [p for p in pairs if power_of_two(p[1] - p[0])]
    uf = UnionFind(max(b for _a, b, _n in pairs) + 1)
    for a, b, _n in kept:
        uf.union(a, b)
    for a, b, n in sorted(
        (p for p in pairs if not power_of_two(p[1] - p[0])), key=lambda p: (-p[2], p[0], p[1])
    ):
        if uf.union(a, b):
            kept.append((a, b, n))
    return sorted(kept)


def connected_components(
    nodes: Iterable[int], edges: Iterable[tuple[int, int, float]]
) -> list[list[int]]:
    """Components (sorted ids), largest first, ties by smallest id.

    Every edge end must be one of ``nodes`` (KeyError otherwise).
    """
    ids = sorted({int(n) for n in nodes})
    index = {n: k for k, n in enumerate(ids)}
    pairs = [(index[int(a)], index[int(b)]) for a, b, _ in edges]
    u = np.array([p[0] for p in pairs], np.int64)
    v = np.array([p[1] for p in pairs], np.int64)
    groups: dict[int, list[int]] = defaultdict(list)
    for n, lab in zip(ids, component_labels(len(ids), u, v).tolist(), strict=True):
        groups[lab].append(n)
    return sorted(groups.values(), key=lambda g: (-len(g), g[0]))


def pick_reference(nodes: Iterable[int], edges: Iterable[tuple[int, int, float]]) -> int:
    """The best-connected subset: largest total edge weight, then degree, then smallest id."""
    nodes = sorted(int(n) for n in nodes)
    if not nodes:
        raise ValueError("pick_reference: no subsets")
    total: dict[int, float] = defaultdict(float)
    degree: dict[int, int] = defaultdict(int)
    for a, b, w in edges:
        for n in (int(a), int(b)):
            total[n] += float(w)
            degree[n] += 1
    return min(nodes, key=lambda n: (-total[n], -degree[n], n))


def spanning_tree(
    root: int, edges: Sequence[Edge], kind: Literal["max_weight", "bfs"] = "max_weight"
) -> list[Edge]:
    """Edges of a spanning tree of ``root``'s component.

    ``max_weight``: Kruskal on weights (ties: smaller ``(a, b)`` first); ``bfs``: breadth-first
    from ``root`` visiting neighbours in ascending id.
    """
    if kind == "bfs":
        adj: dict[int, list[tuple[int, Edge]]] = defaultdict(list)
        for e in edges:
            adj[e.a].append((e.b, e))
            adj[e.b].append((e.a, e))
        seen = {root}
        out: list[Edge] = []
        queue = deque([root])
        while queue:
            n = queue.popleft()
            for m, e in sorted(adj[n], key=lambda x: (x[0], x[1].a, x[1].b)):
                if m not in seen:
                    seen.add(m)
                    out.append(e)
                    queue.append(m)
        return out
    ids = sorted({root} | {e.a for e in edges} | {e.b for e in edges})
    index = {n: k for k, n in enumerate(ids)}
    uf = UnionFind(len(ids))
    kruskal = []
    for e in sorted(edges, key=lambda e: (-e.weight, e.a, e.b)):
        if uf.union(index[e.a], index[e.b]):
            kruskal.append(e)
    # the components do not interact: keep the tree edges of root's component
    root_set = uf.find(index[root])
    return [e for e in kruskal if uf.find(index[e.a]) == root_set]


def chain(root: int, tree: Sequence[Edge]) -> dict[int, Sim3]:
    """``world_from_subset`` by composing the tree's edges outward from ``root`` (= world)."""
    adj: dict[int, list[tuple[int, Sim3]]] = defaultdict(list)
    for e in tree:
        adj[e.a].append((e.b, e.a_from_b))  # W_b = W_a ∘ a_from_b
        adj[e.b].append((e.a, invert_sim3(e.a_from_b)))
    out: dict[int, Sim3] = {root: identity_sim3()}
    queue = deque([root])
    while queue:
        n = queue.popleft()
        for m, n_from_m in adj[n]:
            if m not in out:
                out[m] = compose_sim3(out[n], n_from_m)
                queue.append(m)
    return out


class PoseGraphOptions(BaseModel):
    """Options of :func:`optimise_pose_graph`."""

    model_config = ConfigDict(extra="forbid")

    rotation_sigma_deg: float = Field(1.0, gt=0.0, description="expected edge rotation error")
    translation_sigma: float = Field(
        0.01, gt=0.0, description="expected edge translation error / the subset's scale"
    )
    log_scale_sigma: float = Field(0.01, gt=0.0, description="expected edge log-scale error")
    loss: Literal["cauchy", "huber", "linear"] = "cauchy"
    robust_c: float = Field(3.0, gt=0.0, description="robust kernel width (whitened units)")
    max_iter: int = Field(100, ge=1, description="most Levenberg-Marquardt iterations")
    tol: float = Field(1e-12, gt=0.0, description="stop when the step norm is below this")
    estimate_sigmas_rounds: int = Field(
        0,
        ge=0,
        description="re-estimate the three sigmas from the edge residuals and re-solve, this "
        "many times (the fixed sigmas only set the first round); 0 keeps them fixed. Their "
        "ratio decides how rotation and translation disagreements are traded along cycles",
    )
    min_sigma_inflation: float = Field(
        2.0,
        ge=1.0,
        description="re-estimated sigmas are at least this times the measured edge noise",
    )
    min_redundancy: int = Field(
        5, ge=1, description="edges beyond a spanning tree needed to re-estimate the sigmas"
    )


@dataclass(frozen=True)
class PoseGraphResult:
    """World frames of one component.

    Attributes:
        reference: the subset whose frame is the world.
        world_from_subset: subset id -> Sim(3) mapping its frame to the world.
        method: ``single`` (one subset), ``tree`` (chained; no cycles) or ``pose_graph``.
        edges: the edges used, in input order.
        rotation_error_deg, translation_error_rel, log_scale_error: [E] final per-edge
            disagreement ``E`` (degrees; translation / scale_b; |log s|).
        robust_weight: [E] final robust weights (1 for tree edges).
        outer_iterations: Levenberg-Marquardt iterations run, all sigma rounds together (0
            unless pose_graph).
        sigmas: [3] the final sigmas (rotation deg, translation / scale_b, log scale), empty
            unless pose_graph.
    """

    reference: int
    world_from_subset: dict[int, Sim3]
    method: Literal["single", "tree", "pose_graph"]
    edges: list[Edge] = field(default_factory=list)
    rotation_error_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    translation_error_rel: np.ndarray = field(default_factory=lambda: np.zeros(0))
    log_scale_error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    robust_weight: np.ndarray = field(default_factory=lambda: np.zeros(0))
    outer_iterations: int = 0
    sigmas: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def subset_ids(self) -> list[int]:
        """Sorted subset ids of the component."""
        return sorted(self.world_from_subset)


def _edge_errors(
    world: Mapping[int, Sim3], edges: Sequence[Edge]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-edge (rotation deg, translation / scale_b, |log scale|) of ``E``."""
    rot, tr, ls = [], [], []
    for e in edges:
        pred = compose_sim3(invert_sim3(world[e.a]), world[e.b])
        s, R, t = compose_sim3(invert_sim3(e.a_from_b), pred)
        rot.append(np.degrees(np.linalg.norm(so3_log(R))))
        tr.append(np.linalg.norm(t) / e.scale_b)
        ls.append(abs(np.log(s)))
    return np.array(rot), np.array(tr), np.array(ls)


def _right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """[E, 3, 3] inverse right Jacobians of SO(3) at rotation vectors [E, 3]."""
    theta = np.linalg.norm(phi, axis=-1)
    S = skew(phi)
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    coef = np.where(small, 1.0 / 12.0, 1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th)))
    return np.eye(3) + 0.5 * S + coef[:, None, None] * (S @ S)


def _sigmas_from_residuals(
    raw: np.ndarray, n_edges: int, redundancy: int, configured: np.ndarray, min_inflation: float
) -> np.ndarray:
    """[7] noise levels (rotation rad x3, translation / scale_b x3, log-scale) from the
    unwhitened edge residuals ``raw`` [E, 7].

    Per block, the residual level is the median squared norm over the chi-square median of the
    block's dimension (robust to a few bad edges), inflated by ``E / redundancy`` for the
    parameters fitted away. The three levels keep their measured ratios but are scaled up
    together by ``k = max(min_inflation, min_block(configured / level))``: as loose as the
    configured sigmas allow (so good edges stay far inside the robust kernel), never tighter
    than ``min_inflation`` times the measured noise.
    """
    from scipy.stats import chi2

    inflate = n_edges / max(redundancy, 1)
    level = np.empty(7)
    for cols in ((0, 1, 2), (3, 4, 5), (6,)):
        sq = np.sum(raw[:, cols] ** 2, axis=1)
        var = float(np.median(sq)) / float(chi2.median(len(cols))) * inflate
        level[list(cols)] = max(np.sqrt(var), 1e-9 * float(configured[cols[0]]))
    k = max(min_inflation, float(np.min(configured / level)))
    return k * level


def optimise_pose_graph(
    reference: int,
    edges: Sequence[Edge],
    initial: Mapping[int, Sim3],
    options: PoseGraphOptions | None = None,
) -> PoseGraphResult:
    """Robust Sim(3) pose graph (module docstring) with ``reference`` fixed to the identity.

    Levenberg-Marquardt on the manifold (right perturbations ``W <- W ∘ (e^σ, Exp(ω), τ)``)
    with the analytic Jacobian of the residual, re-weighting every edge by the robust kernel
    at each iteration (IRLS); sparse normal equations, so 100s of subsets take well under a
    second.

    Args:
        reference: the world subset.
        edges: measurements among the subsets of ``initial``.
        initial: subset id -> initial world_from_subset (e.g. :func:`chain`); every edge's
            endpoints must be present.
        options: noise levels and robust kernel.
    """
    from scipy.sparse import coo_matrix, identity
    from scipy.sparse.linalg import spsolve

    opts = options or PoseGraphOptions()
    free = [n for n in sorted(initial) if n != reference]
    col = {n: k for k, n in enumerate(free)}
    E = len(edges)
    ia = np.array([col.get(e.a, -1) for e in edges], np.int64)
    ib = np.array([col.get(e.b, -1) for e in edges], np.int64)
    Ms = np.array([e.a_from_b[0] for e in edges], np.float64)
    MR = np.stack([np.asarray(e.a_from_b[1], np.float64) for e in edges])
    Mt = np.stack([np.asarray(e.a_from_b[2], np.float64) for e in edges])
    scale_b = np.array([e.scale_b for e in edges], np.float64)
    w_edge = np.array([e.weight for e in edges], np.float64)
    w_edge = w_edge / np.median(w_edge)
    sig = np.array(
        [np.radians(opts.rotation_sigma_deg)] * 3 + [opts.translation_sigma] * 3
        + [opts.log_scale_sigma]
    )  # fmt: skip
    configured = sig.copy()
    ls = np.array([np.log(initial[n][0]) for n in free] + [0.0])  # index -1 = reference
    Rs = np.stack([np.asarray(initial[n][1], np.float64) for n in free] + [np.eye(3)])
    ts = np.stack([np.asarray(initial[n][2], np.float64) for n in free] + [np.zeros(3)])

    def residual(
        ls: np.ndarray, Rs: np.ndarray, ts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Whitened residuals [E, 7] and E = (s_E [E], R_E [E,3,3], t_E [E,3])."""
        RaT = np.transpose(Rs[ia], (0, 2, 1))
        sP = np.exp(ls[ib] - ls[ia])
        PR = RaT @ Rs[ib]
        Pt = np.einsum("eij,ej->ei", RaT, ts[ib] - ts[ia]) / np.exp(ls[ia])[:, None]
        MRT = np.transpose(MR, (0, 2, 1))
        RE = MRT @ PR
        tE = np.einsum("eij,ej->ei", MRT, Pt - Mt) / Ms[:, None]
        sE = sP / Ms
        rv = so3_log(RE)
        r = np.concatenate([rv, tE / scale_b[:, None], np.log(sE)[:, None]], axis=1) / sig
        return r, sE, RE, tE

    def kernel(r: np.ndarray) -> tuple[np.ndarray, float]:
        """Robust weights [E] and cost of whitened residuals [E, 7]."""
        u = np.linalg.norm(r, axis=1) / opts.robust_c
        c2 = opts.robust_c**2
        if opts.loss == "cauchy":
            return 1.0 / (1.0 + u * u), float(np.sum(w_edge * 0.5 * c2 * np.log1p(u * u)))
        if opts.loss == "huber":
            rho = np.where(u <= 1.0, 0.5 * u * u, u - 0.5) * c2
            return np.minimum(1.0, 1.0 / np.maximum(u, 1e-300)), float(np.sum(w_edge * rho))
        return np.ones(len(u)), float(np.sum(w_edge * 0.5 * c2 * u * u))

    def jacobian(sE: np.ndarray, RE: np.ndarray, tE: np.ndarray, rv: np.ndarray):
        """Blocks [E, 7, 7] of d r / d(ω, τ, σ) for the a and the b endpoint."""
        Jr_inv = _right_jacobian_inv(rv)
        Jl_inv = np.transpose(Jr_inv, (0, 2, 1))
        MRT = np.transpose(MR, (0, 2, 1))
        Ja = np.zeros((E, 7, 7))
        Jb = np.zeros((E, 7, 7))
        Ja[:, 0:3, 0:3] = -Jl_inv @ MRT
        Ja[:, 3:6, 0:3] = skew(tE) @ MRT + (MRT @ skew(Mt)) / Ms[:, None, None]
        Ja[:, 3:6, 3:6] = -MRT / Ms[:, None, None]
        Ja[:, 3:6, 6] = -tE - np.einsum("eij,ej->ei", MRT, Mt) / Ms[:, None]
        Ja[:, 6, 6] = -1.0
        Jb[:, 0:3, 0:3] = Jr_inv
        Jb[:, 3:6, 3:6] = sE[:, None, None] * RE
        Jb[:, 6, 6] = 1.0
        for J in (Ja, Jb):
            J[:, 3:6, :] /= scale_b[:, None, None]
            J /= sig[None, :, None]
        return Ja, Jb

    def retract(delta: np.ndarray):
        d = delta.reshape(-1, 7)
        dR = so3_exp(d[:, :3])
        n_ls, n_R, n_t = ls.copy(), Rs.copy(), ts.copy()
        k = len(free)
        n_t[:k] = ts[:k] + np.exp(ls[:k])[:, None] * np.einsum("kij,kj->ki", Rs[:k], d[:, 3:6])
        n_R[:k] = Rs[:k] @ dR
        n_ls[:k] = ls[:k] + d[:, 6]
        return n_ls, n_R, n_t

    n_par = 7 * len(free)
    rows_e = np.repeat(np.arange(E) * 7, 49).reshape(E, 7, 7) + np.arange(7)[None, :, None]
    cols_off = np.tile(np.arange(7), 7).reshape(7, 7)[None]
    redundancy = E - len(free)  # edges beyond a spanning tree
    rounds = 1 + (opts.estimate_sigmas_rounds if redundancy >= opts.min_redundancy else 0)
    it = total_it = 0
    r, sE, RE, tE = residual(ls, Rs, ts)
    for rnd in range(rounds):
        if rnd > 0:
            sig[:] = _sigmas_from_residuals(
                r * sig, E, redundancy, configured, opts.min_sigma_inflation
            )
            r, sE, RE, tE = residual(ls, Rs, ts)
        robust, cost = kernel(r)
        lam = 1e-6
        for it in range(1, opts.max_iter + 1 if n_par else 1):  # noqa: B007
            Ja, Jb = jacobian(sE, RE, tE, r[:, :3] * sig[:3])
            data, rows, cols = [], [], []
            for J, idx in ((Ja, ia), (Jb, ib)):
                m = idx >= 0
                data.append(J[m].ravel())
                rows.append(rows_e[m].ravel())
                cols.append((7 * idx[m][:, None, None] + cols_off).ravel())
            J = coo_matrix(
                (np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                shape=(7 * E, n_par),
            ).tocsr()
            wr = np.repeat(w_edge * robust, 7)
            JtW = J.T.multiply(wr[None, :]).tocsr()
            H = (JtW @ J).tocsc()
            g = JtW @ r.ravel()
            diag = H.diagonal()
            improved = False
            for _ in range(20):
                A = H + identity(n_par, format="csc").multiply(lam * np.maximum(diag, 1e-12))
                delta = -spsolve(A.tocsc(), g)
                cand = retract(delta)
                r_c, sE_c, RE_c, tE_c = residual(*cand)
                rob_c, cost_c = kernel(r_c)
                if cost_c <= cost:
                    ls, Rs, ts = cand
                    r, sE, RE, tE, robust = r_c, sE_c, RE_c, tE_c, rob_c
                    step_small = float(np.linalg.norm(delta)) < opts.tol
                    improved = cost_c < cost
                    cost = cost_c
                    lam = max(lam / 10.0, 1e-12)
                    break
                lam *= 10.0
            else:
                break
            if step_small or not improved:
                break
        total_it += it
    world: dict[int, Sim3] = {reference: identity_sim3()}
    for n, k in col.items():
        world[n] = (float(np.exp(ls[k])), Rs[k].copy(), ts[k].copy())
    rot, tr, lse = _edge_errors(world, edges)
    return PoseGraphResult(
        reference=reference,
        world_from_subset=world,
        method="pose_graph",
        edges=list(edges),
        rotation_error_deg=rot,
        translation_error_rel=tr,
        log_scale_error=lse,
        robust_weight=robust,
        outer_iterations=total_it,
        sigmas=np.array([np.degrees(sig[0]), sig[3], sig[6]]),
    )


def _translation(c: np.ndarray) -> Sim3:
    return 1.0, np.eye(3), np.asarray(c, np.float64)


def optimise_centred(
    reference: int,
    edges: Sequence[Edge],
    initial: Mapping[int, Sim3],
    centres: Mapping[int, np.ndarray],
    options: PoseGraphOptions | None = None,
) -> PoseGraphResult:
    """:func:`optimise_pose_graph` with every subset's frame re-centred on ``centres[s]``.

    A subset's origin is arbitrary and may lie far from its cameras; the edge residual's
    translation is measured at the origin of subset b, so a rotation disagreement shows up in
    it multiplied by that distance and the rotation/translation whitening (and the sigmas
    measured from it) no longer describe the errors at the cameras. Re-centring
    (``x = x' + c_s``) measures every disagreement where the subset's cameras are:
    ``a'_from_b' = T(-c_a) a_from_b T(c_b)``, ``W'_s = W_s T(c_s)``, and afterwards
    ``W_s = T(c_ref) W'_s T(-c_s)`` keeps the reference at the identity.

    Args:
        centres: subset id -> [3] a point near its cameras (subset units), e.g. their
            centroid; subsets without one keep their origin.
    """
    zero = np.zeros(3)
    c = {n: np.asarray(centres.get(n, zero), np.float64) for n in initial}
    moved = [
        Edge(
            e.a, e.b,
            compose_sim3(compose_sim3(_translation(-c[e.a]), e.a_from_b), _translation(c[e.b])),
            e.weight, e.scale_a, e.scale_b,
        )
        for e in edges
    ]  # fmt: skip
    init = {n: compose_sim3(W, _translation(c[n])) for n, W in initial.items()}
    res = optimise_pose_graph(reference, moved, init, options)
    back = {
        n: compose_sim3(compose_sim3(_translation(c[reference]), W), _translation(-c[n]))
        for n, W in res.world_from_subset.items()
    }
    back[reference] = identity_sim3()
    rot, tr, lse = _edge_errors(back, edges)
    return replace(
        res,
        world_from_subset=back,
        edges=list(edges),
        rotation_error_deg=rot,
        translation_error_rel=tr,
        log_scale_error=lse,
    )


def solve_world_frames(
    nodes: Iterable[int],
    edges: Sequence[Edge],
    options: PoseGraphOptions | None = None,
    *,
    reference: int | None = None,
    centres: Mapping[int, np.ndarray] | None = None,
) -> list[PoseGraphResult]:
    """World frames of every connected component, largest component first.

    Each component gets its own reference (``reference`` when it lies in it, else
    :func:`pick_reference`), is chained along its maximum-weight spanning tree, and, when it has
    cycles, refined by :func:`optimise_pose_graph` (:func:`optimise_centred` when ``centres``,
    subset id -> a point near its cameras in its units, are given: recommended). Isolated
    subsets are ``single`` components; the caller keeps the largest component and reports the
    others.
    """
    node_list = sorted({int(n) for n in nodes} | {e.a for e in edges} | {e.b for e in edges})
    pairs = [(e.a, e.b, e.weight) for e in edges]
    out: list[PoseGraphResult] = []
    for comp in connected_components(node_list, pairs):
        members = set(comp)
        sub = [e for e in edges if e.a in members]
        ref = (
            reference
            if reference is not None and reference in members
            else pick_reference(comp, [(e.a, e.b, e.weight) for e in sub])
        )
        if not sub:
            out.append(PoseGraphResult(ref, {ref: identity_sim3()}, "single"))
            continue
        tree = spanning_tree(ref, sub, "max_weight")
        init = chain(ref, tree)
        if len(sub) == len(tree):
            rot, tr, lse = _edge_errors(init, sub)
            out.append(
                PoseGraphResult(ref, init, "tree", list(sub), rot, tr, lse, np.ones(len(sub)))
            )
            continue
        if centres is None:
            out.append(optimise_pose_graph(ref, sub, init, options))
        else:
            out.append(optimise_centred(ref, sub, init, centres, options))
    return out


def rank_components(
    results: Sequence[PoseGraphResult], registered: Mapping[int, np.ndarray]
) -> list[PoseGraphResult]:
    """Components best first: most distinct registered images, then most subsets, then the
    lowest subset id (``registered``: subset id -> [R] image ids it registered). The first is
    the one ``align`` keeps: the place with the most images, not the most subsets."""

    def key(res: PoseGraphResult) -> tuple[int, int, int]:
        images = set().union(*(registered[s].tolist() for s in res.world_from_subset))
        return (-len(images), -len(res.world_from_subset), min(res.world_from_subset))

    return sorted(results, key=key)
