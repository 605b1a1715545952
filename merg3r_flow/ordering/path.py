"""Maximum-weight Hamiltonian path over the similarity graph (the pseudo-video order P*).

``solve_path`` maximises the sum of similarities of consecutive images:

1. N <= ``exact_max_n``: exact dynamic programme over subsets (Held-Karp, O(2^N N^2)).
2. Otherwise: greedy-edge construction (:mod:`.construct`) then 2-opt / Or-opt local search
   with neighbour lists (:mod:`.local_search`). Deterministic for a given seed (unless a time
   limit is set).

It works from any :class:`~merg3r_flow.ordering.oracle.Similarity` (dense matrix, descriptors or
a top-k graph alone).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from merg3r_flow.ordering.construct import greedy_path
from merg3r_flow.ordering.eject import eject_segments
from merg3r_flow.ordering.local_search import local_search
from merg3r_flow.ordering.oracle import Similarity, as_similarity
from merg3r_flow.ordering.similarity import TopKGraph


@dataclass(frozen=True)
class PathSolution:
    """A Hamiltonian path and how it was found.

    Attributes:
        path: [N] int64 image indices in path order.
        weight: sum of consecutive similarities along ``path``.
        construction_weight: weight of the path before local search.
        moves: improving local-search moves applied.
        exact: True when the path is a proven optimum (dynamic programme).
    """

    path: np.ndarray
    weight: float
    construction_weight: float
    moves: int
    exact: bool


def consecutive_similarities(path: np.ndarray, sim: Similarity) -> np.ndarray:
    """[len(path)] float64: similarity of each image to the next one on the path; last is NaN."""
    path = np.asarray(path, np.int64)
    out = np.full(path.size, np.nan)
    if path.size > 1:
        out[:-1] = sim.pairs(path[:-1], path[1:])
    return out


def path_weight(path: np.ndarray, sim: np.ndarray | TopKGraph | Similarity) -> float:
    """Sum of consecutive similarities along ``path`` (0 for fewer than 2 images)."""
    s = as_similarity(sim)
    return float(np.nansum(consecutive_similarities(path, s))) if len(path) > 1 else 0.0


def exact_path(sim: Similarity) -> np.ndarray:
    """Optimal path by dynamic programming over subsets; use for N <= ~12 only."""
    n = sim.n
    if n <= 2:
        return np.arange(n, dtype=np.int64)
    idx = np.arange(n)
    W = sim.block(idx, idx)
    full = 1 << n
    dp = np.full((full, n), -np.inf)
    parent = np.full((full, n), -1, np.int64)
    for v in range(n):
        dp[1 << v, v] = 0.0
    member = ((np.arange(full)[:, None] >> idx[None, :]) & 1).astype(bool)
    for mask in range(1, full):
        if mask & (mask - 1) == 0:
            continue
        prev_ok = member[mask]
        for v in np.flatnonzero(prev_ok):
            prev = mask ^ (1 << int(v))
            cand = dp[prev] + W[:, v]
            cand[~member[prev]] = -np.inf
            u = int(np.argmax(cand))
            dp[mask, v] = cand[u]
            parent[mask, v] = u
    mask = full - 1
    v = int(np.argmax(dp[mask]))
    out = [v]
    while parent[mask, v] >= 0:
        u = int(parent[mask, v])
        mask ^= 1 << v
        v = u
        out.append(v)
    return np.asarray(out[::-1], np.int64)


def solve_path(
    similarity: np.ndarray | TopKGraph | Similarity,
    k: int = 10,
    seed: int = 0,
    local_search_enabled: bool = True,
    or_opt: bool = True,
    max_improvements: int = 1_000_000,
    time_limit_s: float | None = None,
    exact_max_n: int = 9,
) -> PathSolution:
    """Approximate the Hamiltonian path maximising the sum of consecutive similarities.

    Args:
        similarity: a dense [N, N] matrix, an exact :class:`TopKGraph`, or a Similarity.
        k: neighbours per image for construction candidates and local-search lists.
        seed: tie-breaking seed.
        local_search_enabled: run 2-opt / Or-opt after construction.
        or_opt: include Or-opt moves.
        max_improvements: local-search move budget.
        time_limit_s: optional local-search wall-clock limit (timing-dependent result).
        exact_max_n: solve exactly by dynamic programming up to this N.
    """
    sim = as_similarity(similarity)
    n = sim.n
    if n <= max(2, exact_max_n):
        path = exact_path(sim)
        wt = path_weight(path, sim)
        return PathSolution(path, wt, wt, 0, exact=True)
    graph = sim.neighbours(k)
    path = greedy_path(sim, graph, seed=seed)
    w0 = path_weight(path, sim)
    moves = 0
    if local_search_enabled:

        def improve(p: np.ndarray) -> tuple[np.ndarray, int]:
            return local_search(
                p,
                sim,
                graph,
                max_improvements=max_improvements,
                time_limit_s=time_limit_s,
                or_opt=or_opt,
            )

        path, moves = improve(path)
        path, ejected = eject_segments(path, sim, graph)
        if ejected:
            path, more = improve(path)
            moves += ejected + more
    return PathSolution(path, path_weight(path, sim), w0, moves, exact=False)
