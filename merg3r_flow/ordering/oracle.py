"""Uniform access to pairwise similarities, whatever their source.

The path solver, the bounds, the outlier detector and the partitioners read similarities through
a :class:`Similarity` object, so they work from descriptors, from a dense matrix M (for instance
an externally computed DINO mixed score) or from a sparse top-k graph alone.

- :class:`DenseSimilarity`: an [N, N] matrix; every pair is exact.
- :class:`DescriptorSimilarity`: [N, D] unit descriptors; a pair is one dot product (exact).
- :class:`GraphSimilarity`: a :class:`TopKGraph` only; a listed pair (in either direction) is
  exact, an unlisted pair reads as ``missing`` (default -1, the smallest cosine, so a path weight
  computed from it is a lower bound of the true one).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from merg3r_flow.errors import InputError
from merg3r_flow.ordering.similarity import (
    TopKGraph,
    normalize_descriptors,
    row_medians,
    topk_from_matrix,
    topk_graph,
)

SourceKind = Literal["dense", "descriptors", "graph"]


class Similarity:
    """Base class: pairwise similarity of N images (indices 0..N-1), higher = more similar."""

    kind: SourceKind
    n: int
    exact: bool  # True when every pair is known exactly

    def pair(self, i: int, j: int) -> float:
        """Similarity of images i and j (python ints)."""
        raise NotImplementedError

    def pairs(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """[P] float64 similarities of the index pairs (i[p], j[p])."""
        raise NotImplementedError

    def block(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """[len(rows), len(cols)] float64 similarities."""
        raise NotImplementedError

    def neighbours(self, k: int) -> TopKGraph:
        """The exact top-min(k, N-1) neighbour graph."""
        raise NotImplementedError

    def median(self, i: int) -> float:
        """Median similarity of image i to all other images."""
        raise NotImplementedError


class DenseSimilarity(Similarity):
    """Similarities from a dense symmetric [N, N] matrix (float32 or float64)."""

    kind: SourceKind = "dense"
    exact = True

    def __init__(self, matrix: np.ndarray, block_size: int = 2048) -> None:
        m = np.asarray(matrix)
        if m.ndim != 2 or m.shape[0] != m.shape[1]:
            raise InputError(f"similarity matrix must be square [N, N], got shape {m.shape}")
        if not np.isfinite(m).all():
            raise InputError("similarity matrix contains NaN or inf values")
        self.matrix = m
        self.n = int(m.shape[0])
        self._block_size = block_size
        self._graph: TopKGraph | None = None

    def pair(self, i: int, j: int) -> float:
        return float(self.matrix[i, j])

    def pairs(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return self.matrix[i, j].astype(np.float64)

    def block(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return self.matrix[np.ix_(rows, cols)].astype(np.float64)

    def neighbours(self, k: int) -> TopKGraph:
        k = min(k, self.n - 1)
        if self._graph is None or self._graph.k < k:
            self._graph = topk_from_matrix(self.matrix, k, self._block_size)
        return self._graph if self._graph.k == k else self._graph.truncate(k)

    def median(self, i: int) -> float:
        row = np.delete(np.asarray(self.matrix[i], np.float64), i)
        return float(np.median(row)) if row.size else 0.0


class DescriptorSimilarity(Similarity):
    """Cosine similarities of [N, D] descriptors, computed on demand (M is never formed)."""

    kind: SourceKind = "descriptors"
    exact = True

    def __init__(self, descriptors: np.ndarray, block_size: int = 1024) -> None:
        self.x = normalize_descriptors(descriptors)
        self.n = int(self.x.shape[0])
        self._block_size = block_size
        self._graph: TopKGraph | None = None
        self._medians: np.ndarray | None = None

    def pair(self, i: int, j: int) -> float:
        return float(np.dot(self.x[i], self.x[j]))

    def pairs(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return np.einsum("pd,pd->p", self.x[i], self.x[j]).astype(np.float64)

    def block(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return (self.x[rows] @ self.x[cols].T).astype(np.float64)

    def neighbours(self, k: int) -> TopKGraph:
        k = min(k, self.n - 1)
        if self._graph is None or self._graph.k < k:
            self._graph = topk_graph(self.x, k, self._block_size)
        return self._graph if self._graph.k == k else self._graph.truncate(k)

    def set_neighbours(self, graph: TopKGraph) -> None:
        """Reuse an already computed exact graph of these descriptors."""
        self._graph = graph

    def median(self, i: int) -> float:
        if self._medians is None:
            self._medians = row_medians(self.x, self._block_size)
        return float(self._medians[i])


class GraphSimilarity(Similarity):
    """Similarities known only on the edges of a top-k graph; other pairs read ``missing``."""

    kind: SourceKind = "graph"
    exact = False

    def __init__(self, graph: TopKGraph, missing: float = -1.0) -> None:
        self.graph = graph
        self.n = graph.n
        self.missing = float(missing)
        src = np.repeat(np.arange(self.n, dtype=np.int64), graph.k)
        dst = graph.indices.reshape(-1)
        val = graph.scores.reshape(-1).astype(np.float64)
        keys = np.concatenate([src * self.n + dst, dst * self.n + src])
        vals = np.concatenate([val, val])
        order = np.argsort(keys, kind="stable")
        keys, vals = keys[order], vals[order]
        first = np.ones(keys.size, bool)
        first[1:] = keys[1:] != keys[:-1]
        self._keys, self._vals = keys[first], vals[first]
        self._dict: dict[int, float] = dict(
            zip(self._keys.tolist(), self._vals.tolist(), strict=False)
        )

    def pair(self, i: int, j: int) -> float:
        return self._dict.get(i * self.n + j, self.missing)

    def pairs(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        keys = np.asarray(i, np.int64) * self.n + np.asarray(j, np.int64)
        pos = np.searchsorted(self._keys, keys)
        pos = np.minimum(pos, self._keys.size - 1)
        found = self._keys[pos] == keys
        return np.where(found, self._vals[pos], self.missing)

    def block(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        r = np.repeat(np.asarray(rows, np.int64), len(cols))
        c = np.tile(np.asarray(cols, np.int64), len(rows))
        return self.pairs(r, c).reshape(len(rows), len(cols))

    def neighbours(self, k: int) -> TopKGraph:
        k = min(k, self.graph.k)
        return self.graph if k == self.graph.k else self.graph.truncate(k)

    def median(self, i: int) -> float:
        # Only k of the N-1 similarities are known; the others are at most the k-th score, so
        # for k < (N-1)/2 the true median is at most scores[i, -1]. That value is used.
        return float(self.graph.scores[i, -1])


def as_similarity(
    source: np.ndarray | TopKGraph | Similarity, *, descriptors: bool = False
) -> Similarity:
    """Wrap a dense matrix, a top-k graph or descriptors (``descriptors=True``) as a Similarity."""
    if isinstance(source, Similarity):
        return source
    if isinstance(source, TopKGraph):
        return GraphSimilarity(source)
    if descriptors:
        return DescriptorSimilarity(source)
    return DenseSimilarity(source)


def subset_similarity(sim: Similarity, kept: np.ndarray) -> Similarity:
    """The similarity among the images ``kept`` (renumbered 0..len(kept)-1)."""
    kept = np.asarray(kept, np.int64)
    if kept.size == sim.n and np.array_equal(kept, np.arange(sim.n)):
        return sim
    if isinstance(sim, DenseSimilarity):
        return DenseSimilarity(sim.matrix[np.ix_(kept, kept)])
    if isinstance(sim, DescriptorSimilarity):
        out = DescriptorSimilarity(sim.x[kept])
        if sim._graph is not None:
            g = sim._graph.restrict(kept)
            if g is not None:
                out.set_neighbours(g)
        return out
    if isinstance(sim, GraphSimilarity):
        g = sim.graph.restrict(kept)
        if g is None:
            raise InputError(
                "too few top-k neighbours survive outlier removal; supply a graph with larger k"
            )
        return GraphSimilarity(g, sim.missing)
    raise TypeError(f"unsupported similarity source {type(sim).__name__}")
