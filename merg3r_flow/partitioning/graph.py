"""Graph-clustering partition on the similarity M (the paper's ablation baseline).

1. Cluster sizes come from the window layout of :mod:`.layout` (S windows of balanced sizes
   z_s): cluster 0 gets z_0 images, cluster s > 0 gets z_s - O ("new" images).
2. Images are split by recursive spectral bisection of the similarity graph (top-k edges plus
   the path's consecutive edges, which keep it connected; weights max(similarity, 0) + 1e-3):
   a node set is ordered by its Fiedler vector (second eigenvector of the normalised adjacency)
   and cut at exactly the sum of the first half of its target sizes; the side with the smaller
   mean path position goes first. Leaves, left to right, are the clusters in chain order.
3. Within cluster s the images most similar to cluster s + 1 (largest best similarity) go last.
   Concatenating the clusters gives a sequence Q; subset s is window s of Q, i.e. cluster s plus
   the last O images of what precedes it. Consecutive subsets therefore share exactly O images
   (the images of cluster s closest to cluster s + 1), every subset has at most T images and the
   subset graph is a chain. N <= T gives one subset.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.ordering.oracle import Similarity
from merg3r_flow.partitioning.layout import window_layout, windows


def _fiedler_order(nodes: np.ndarray, sim: Similarity, rank: np.ndarray, k: int) -> np.ndarray:
    """``nodes`` sorted by the Fiedler vector of their induced similarity graph."""
    n = nodes.size
    local = np.full(sim.n, -1, np.int64)
    local[nodes] = np.arange(n)
    graph = sim.neighbours(k)
    src = np.repeat(np.arange(n), graph.k)
    dst = local[graph.indices[nodes].reshape(-1)]
    wts = graph.scores[nodes].reshape(-1).astype(np.float64)
    ok = dst >= 0
    src, dst, wts = src[ok], dst[ok], wts[ok]
    by_path = np.argsort(rank[nodes], kind="stable")
    ps, pd = by_path[:-1], by_path[1:]
    pw = sim.pairs(nodes[ps], nodes[pd])
    src = np.concatenate([src, ps])
    dst = np.concatenate([dst, pd])
    wts = np.maximum(np.concatenate([wts, pw]), 0.0) + 1e-3
    from scipy.sparse import coo_matrix

    a = coo_matrix((wts, (src, dst)), shape=(n, n)).tocsr()
    a = a.maximum(a.T)
    deg = np.asarray(a.sum(axis=1)).ravel()
    dinv = 1.0 / np.sqrt(deg)
    norm = a.multiply(dinv[:, None]).multiply(dinv[None, :]).tocsr()
    if n <= 400:
        vals, vecs = np.linalg.eigh(norm.toarray())
        vec = vecs[:, -2]
    else:
        from scipy.sparse.linalg import eigsh

        v0 = np.random.default_rng(0).uniform(0.5, 1.5, n)
        vals, vecs = eigsh(norm, k=2, which="LA", v0=v0, tol=1e-6, maxiter=5000)
        vec = vecs[:, int(np.argsort(vals)[0])]
    fied = vec * dinv
    return nodes[np.lexsort((rank[nodes], fied))]


def _bisect(
    nodes: np.ndarray, counts: list[int], sim: Similarity, rank: np.ndarray, k: int
) -> list[np.ndarray]:
    if len(counts) == 1:
        return [nodes]
    half = len(counts) // 2
    n_left = sum(counts[:half])
    if nodes.size <= 3:
        order = nodes[np.argsort(rank[nodes], kind="stable")]
    else:
        order = _fiedler_order(nodes, sim, rank, k)
    left, right = order[:n_left], order[n_left:]
    rev = order[::-1]
    left_r, right_r = rev[:n_left], rev[n_left:]
    # Choose the orientation whose first part lies earlier on the path.
    if rank[left_r].mean() - rank[right_r].mean() < rank[left].mean() - rank[right].mean():
        left, right = left_r, right_r
    return _bisect(left, counts[:half], sim, rank, k) + _bisect(right, counts[half:], sim, rank, k)


def graph_members(
    path: np.ndarray, sim: Similarity, subset_size: int, overlap: int, k: int = 10
) -> list[np.ndarray]:
    """Member images of each graph-clustering subset (see module docstring)."""
    path = np.asarray(path, np.int64)
    layout = window_layout(path.size, subset_size, overlap)
    if len(layout) == 1:
        return [path.copy()]
    counts = [layout[0][1]] + [size - overlap for _, size in layout[1:]]
    rank = np.full(sim.n, -1, np.int64)
    rank[path] = np.arange(path.size)
    clusters = _bisect(path.copy(), counts, sim, rank, k)
    blocks = []
    for s, c in enumerate(clusters):
        c = c[np.argsort(rank[c], kind="stable")]
        if s + 1 < len(clusters):
            closeness = sim.block(c, clusters[s + 1]).max(axis=1)
            c = c[np.lexsort((rank[c], closeness))]
        blocks.append(c)
    q = np.concatenate(blocks)
    return [w.copy() for w in windows(q, subset_size, overlap)]
