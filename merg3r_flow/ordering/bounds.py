"""Provable upper bounds on the weight of any Hamiltonian path (so the path's gap is known).

Let w_ij be the similarity, t1(v) >= t2(v) the two best similarities of image v to others.

Degree bound. A path has N - 1 edges; its weight is half the sum over images of the weights of
their path edges. An interior image has two path edges (at most t1 + t2), an end image one (at
most t1). Hence W <= (sum_v (t1(v) + t2(v)) - (two smallest t2)) / 2.

Lagrangian spanning-tree bound (a 1-tree / Held-Karp style relaxation for paths). A path is a
spanning tree, and for any multipliers pi, W(P) = sum_{e in P} (w_e - pi_i - pi_j)
+ sum_v pi_v deg_P(v) <= MaxST(w - pi_i - pi_j) + 2 sum pi - (two smallest pi). The maximum
spanning tree of the *complete* graph is bounded from the exact top-k graph alone: an unlisted
pair (i, j) has w_ij <= min(a_i, a_j), a_v = k-th best similarity of v, so its reduced weight is
at most min(g_i, g_j) with g_v = a_v - pi_v - min(pi). Adding a star from c = argmax g with edge
weights max(g_j, known reduced weight) makes every unlisted edge a lightest edge of a cycle, so
MaxST(listed edges + star) >= MaxST(complete graph). pi is improved by subgradient steps; every
iterate is a valid bound and the smallest is kept.

Both are widened by 1e-6 N, more than the rounding of float32 scores. Both need the graph to
be exact (row v holds v's true k best similarities), which
:func:`~merg3r_flow.ordering.similarity.topk_graph` guarantees; with a dense matrix the graph is
derived exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from merg3r_flow.ordering.oracle import Similarity, as_similarity
from merg3r_flow.ordering.similarity import TopKGraph


@dataclass(frozen=True)
class PathBounds:
    """Upper bounds on the best Hamiltonian path weight.

    Attributes:
        degree: the degree (two best similarities) bound.
        spanning_tree: the Lagrangian spanning-tree bound (inf when not computed).
        best: min(degree, spanning_tree).
    """

    degree: float
    spanning_tree: float
    best: float


def degree_bound(graph: TopKGraph) -> float:
    """Half the sum of each image's two best similarities, minus the two smallest second bests."""
    n = graph.n
    if n < 2:
        return 0.0
    if n == 2:
        return float(graph.scores[0, 0])
    t = graph.scores[:, :2].astype(np.float64)
    t2 = np.sort(t[:, 1])
    return float(0.5 * (t.sum() - t2[0] - t2[1]))


def _max_spanning_tree(
    n: int, src: np.ndarray, dst: np.ndarray, w: np.ndarray
) -> tuple[float, np.ndarray]:
    """Maximum spanning tree weight and node degrees of a connected graph (edge lists)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    # Shift weights to strictly positive costs; all spanning trees have n - 1 edges.
    shift = float(w.max()) + 1.0
    cost = shift - w
    g = coo_matrix((cost, (src, dst)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(g).tocoo()
    total = float((n - 1) * shift - tree.data.sum())
    deg = np.bincount(tree.row, minlength=n) + np.bincount(tree.col, minlength=n)
    return total, deg


def spanning_tree_bound(
    graph: TopKGraph, iterations: int = 50, target: float | None = None
) -> float:
    """Lagrangian maximum-spanning-tree bound (see module docstring); valid for any iteration.

    Args:
        graph: exact top-k graph (k >= 1).
        iterations: subgradient iterations.
        target: a known path weight (a lower bound of the optimum) to size the steps.
    """
    n = graph.n
    if n < 2:
        return 0.0
    if n == 2:
        return float(graph.scores[0, 0])
    src = np.repeat(np.arange(n, dtype=np.int64), graph.k)
    dst = graph.indices.reshape(-1)
    w = graph.scores.reshape(-1).astype(np.float64)
    lo, hi = np.minimum(src, dst), np.maximum(src, dst)
    key, first = np.unique(lo * n + hi, return_index=True)
    lo, hi, w = lo[first], hi[first], w[first]
    a = graph.scores[:, -1].astype(np.float64)
    pi = np.zeros(n)
    best = np.inf
    step_scale = 1.0
    for _ in range(max(1, iterations)):
        g = a - pi - pi.min()
        c = int(np.argmax(g))
        red = w - pi[lo] - pi[hi]
        # Star edges from c; where (c, j) is listed keep the larger value.
        others = np.delete(np.arange(n), c)
        star_w = g[others].copy()
        sl, sh = np.minimum(c, others), np.maximum(c, others)
        star_key = sl * n + sh
        pos = np.searchsorted(key, star_key)
        pos = np.minimum(pos, key.size - 1)
        hit = key[pos] == star_key
        star_w[hit] = np.maximum(star_w[hit], red[pos[hit]])
        keep = np.ones(lo.size, bool)
        keep[pos[hit]] = False  # those pairs are carried by the star edge
        all_src = np.concatenate([lo[keep], sl])
        all_dst = np.concatenate([hi[keep], sh])
        all_w = np.concatenate([red[keep], star_w])
        mst, deg = _max_spanning_tree(n, all_src, all_dst, all_w)
        two_small = np.argsort(pi, kind="stable")[:2]
        bound = mst + 2.0 * pi.sum() - pi[two_small].sum()
        best = min(best, bound)
        sub = deg.astype(np.float64) - 2.0
        sub[two_small] += 1.0
        norm2 = float(sub @ sub)
        if norm2 == 0.0:
            break  # the relaxed tree is a path: the bound is tight
        gap = (bound - target) if target is not None else 0.01 * abs(bound) + 1e-3
        pi = pi + step_scale * max(gap, 1e-6) / norm2 * sub
        step_scale *= 0.95
    return float(best)


def path_upper_bound(
    similarity: np.ndarray | TopKGraph | Similarity,
    k: int = 10,
    iterations: int = 50,
    target: float | None = None,
) -> PathBounds:
    """Upper bounds on the maximum Hamiltonian path weight.

    Args:
        similarity: dense [N, N] matrix, exact top-k graph or Similarity.
        k: neighbours used (the graph is truncated or derived to this k).
        iterations: subgradient iterations of the spanning-tree bound (0 = skip it).
        target: a known path weight, to size the subgradient steps.
    """
    sim = as_similarity(similarity)
    n = sim.n
    if n < 2:
        return PathBounds(0.0, 0.0, 0.0)
    graph = sim.neighbours(max(2, min(k, n - 1)))
    # Stored scores are float32: widen by their worst-case rounding so the bound stays provable.
    slack = 1e-6 * n
    deg = degree_bound(graph) + slack
    st = spanning_tree_bound(graph, iterations, target) + slack if iterations > 0 else np.inf
    return PathBounds(deg, st, float(min(deg, st)))
