"""Construction of an initial Hamiltonian path: greedy edge matching plus fragment joining.

Greedy edge: candidate edges (the top-k graph, both directions merged) are taken by decreasing
similarity; an edge is accepted when both its images still have fewer than two path edges and
it does not close a cycle. The result is a set of path fragments (an isolated image is a fragment
of one). Fragments are then joined: the end images of all fragments are compared pairwise
(block-wise, a bounded number of best partners each) and joined greedily by the same rule,
round after round, until one path remains.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.graphs import UnionFind
from merg3r_flow.ordering.oracle import Similarity
from merg3r_flow.ordering.similarity import TopKGraph


def _greedy_accept(
    src: np.ndarray,
    dst: np.ndarray,
    degree: list[int],
    adj: list[list[int]],
    uf: UnionFind,
) -> int:
    """Accept edges (already sorted best first) under the degree-2 / no-cycle rule."""
    accepted = 0
    for a, b in zip(src.tolist(), dst.tolist(), strict=False):
        if degree[a] >= 2 or degree[b] >= 2:
            continue
        if not uf.union(a, b):
            continue  # would close a cycle
        degree[a] += 1
        degree[b] += 1
        adj[a].append(b)
        adj[b].append(a)
        accepted += 1
    return accepted


def _sorted_edges(
    src: np.ndarray, dst: np.ndarray, w: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges sorted by decreasing weight; ties broken by a seeded key."""
    lo, hi = np.minimum(src, dst), np.maximum(src, dst)
    keep = lo != hi
    lo, hi, w = lo[keep], hi[keep], w[keep]
    n = int(max(hi.max(initial=0), 0)) + 1
    key = lo * n + hi
    _, first = np.unique(key, return_index=True)
    lo, hi, w = lo[first], hi[first], w[first]
    tie = rng.permutation(lo.size)
    order = np.lexsort((tie, -w))
    return lo[order], hi[order]


def greedy_path(
    sim: Similarity, graph: TopKGraph, seed: int = 0, join_candidates: int = 8
) -> np.ndarray:
    """A Hamiltonian path over all N images by greedy edge matching and fragment joining.

    Args:
        sim: pairwise similarities (used to join fragments).
        graph: candidate edges (exact or not; only used as candidates).
        seed: tie-breaking seed.
        join_candidates: best partners considered per fragment end in each joining round.

    Returns:
        [N] int64 image indices in path order.
    """
    n = sim.n
    if n == 1:
        return np.zeros(1, np.int64)
    rng = np.random.default_rng(seed)
    degree = [0] * n
    adj: list[list[int]] = [[] for _ in range(n)]
    uf = UnionFind(n)
    src = np.repeat(np.arange(n, dtype=np.int64), graph.k)
    dst = graph.indices.reshape(-1)
    w = graph.scores.reshape(-1).astype(np.float64)
    a, b = _sorted_edges(src, dst, w, rng)
    n_edges = _greedy_accept(a, b, degree, adj, uf)
    # Join fragments until a single path remains (n - 1 edges).
    while n_edges < n - 1:
        ends = np.array([v for v in range(n) if degree[v] < 2], np.int64)
        comp = np.array([uf.find(int(v)) for v in ends], np.int64)
        m = min(join_candidates, ends.size - 1)
        cand_src: list[np.ndarray] = []
        cand_dst: list[np.ndarray] = []
        cand_w: list[np.ndarray] = []
        step = max(1, 4_000_000 // max(ends.size, 1))
        for start in range(0, ends.size, step):
            rows = ends[start : start + step]
            blk = sim.block(rows, ends)
            blk[comp[start : start + step, None] == comp[None, :]] = -np.inf
            part = np.argpartition(-blk, m - 1, axis=1)[:, :m]
            vals = np.take_along_axis(blk, part, axis=1)
            ok = np.isfinite(vals)
            cand_src.append(np.repeat(rows, m)[ok.reshape(-1)])
            cand_dst.append(ends[part][ok])
            cand_w.append(vals[ok])
        s, d = _sorted_edges(
            np.concatenate(cand_src), np.concatenate(cand_dst), np.concatenate(cand_w), rng
        )
        n_edges += _greedy_accept(s, d, degree, adj, uf)
    start = next(v for v in range(n) if degree[v] <= 1)
    path = [start]
    prev, cur = -1, start
    for _ in range(n - 1):
        nxt = adj[cur][0] if adj[cur][0] != prev else adj[cur][1]
        path.append(nxt)
        prev, cur = cur, nxt
    return np.asarray(path, np.int64)
