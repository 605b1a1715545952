"""Graph primitives shared by the stages: connected components and a small union-find.

Nodes are the integers ``0..N-1``; callers with other ids map them first.

- :func:`component_labels`: plain labelling of the connected components of an undirected
  edge list (scipy's ``csgraph.connected_components``), numbered in order of each
  component's smallest node, so the numbering does not depend on the edge order.
- :class:`UnionFind`: disjoint sets merged one union at a time, for the algorithms that
  interleave merging with queries (Kruskal-like path and tree construction, conflict-aware
  track splitting, "next free slot" lookups). It has no union by rank: the caller decides
  which root survives a union, since that choice is part of their tie-breaking.
"""

from __future__ import annotations

import numpy as np


def index_dtype(largest: int) -> type:
    """The narrowest of int32 / int64 that holds ids up to ``largest`` (int32 halves the memory
    of the edge lists of millions of matches)."""
    return np.int32 if largest < 2**31 else np.int64


def integer_ids(values: np.ndarray) -> np.ndarray:
    """``values`` as a flat integer array, kept in its own width when it is one already."""
    a = np.asarray(values).reshape(-1)
    return a if a.dtype.kind in "iu" else a.astype(np.int64)


def component_labels(num_nodes: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[num_nodes] int64 component label of every node of the undirected graph ``(u, v)``.

    Labels are ``0..C-1`` in order of each component's smallest node (node 0 is in component
    0, the smallest node outside it in component 1, ...); an isolated node is a component of
    its own. Repeated edges and self-loops are allowed.

    Args:
        num_nodes: N, the number of nodes.
        u, v: [E] int node ids in ``[0, N)`` of the edges' two ends.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    # integer ids in their own width (int32 keeps a graph of millions of edges at half the
    # memory), the edge list turned into CSR before scipy adds its transpose
    u, v = integer_ids(u), integer_ids(v)
    if num_nodes == 0:
        return np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(u.size), (u, v)), shape=(num_nodes, num_nodes)).tocsr()
    _, raw = connected_components(graph, directed=False)
    del graph
    # renumber by first occurrence (smallest node) whatever scipy's own numbering
    _, first, inverse = np.unique(raw, return_index=True, return_inverse=True)
    rank = np.empty(first.size, np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    return rank[inverse.reshape(-1)]


def smallest_member(labels: np.ndarray) -> np.ndarray:
    """[C] int64 smallest node of each component, for labels from :func:`component_labels`."""
    labels = np.asarray(labels, np.int64)
    return np.unique(labels, return_index=True)[1].astype(np.int64)


class UnionFind:
    """Disjoint sets of the integers ``0..n-1`` with full path compression.

    :meth:`union` ``(a, b)`` keeps the root of ``b``'s set as the root of the merged set, so a
    caller picks the surviving root by the argument order.
    """

    def __init__(self, n: int) -> None:
        self.parent: list[int] = list(range(n))

    def find(self, x: int) -> int:
        """The root of ``x``'s set (compressing the path from ``x`` to it)."""
        parent = self.parent
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    def union(self, a: int, b: int) -> bool:
        """Merge ``a``'s set into ``b``'s (``b``'s root stays the root); False when ``a`` and
        ``b`` were already in one set (nothing changes)."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[ra] = rb
        return True
