"""Cosine similarity between global image descriptors: dense matrix and sparse top-k graph.

Both are computed block-wise so that the working memory of one block is bounded by
``block_size x N`` float32 values on top of the output. Similarities are cosines in [-1, 1]
(higher = more similar). Rows of the input are L2-normalised here again (the embed stage already
normalises them); a row of zeros has similarity 0 to everything.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from merg3r_flow.errors import InputError

Representation = Literal["dense", "sparse"]


@dataclass(frozen=True)
class TopKGraph:
    """The k most similar other images of every image (self excluded).

    Attributes:
        indices: [N, k] int64 image indices, each row sorted by decreasing similarity.
        scores: [N, k] float32 cosine similarities matching ``indices``.

    A graph built by :func:`topk_graph` or :func:`topk_from_matrix` is *exact*: row ``i`` holds
    the true k best similarities of image ``i``, so every image not listed in row ``i`` has a
    similarity to ``i`` of at most ``scores[i, -1]``. The upper bounds rely on that.
    """

    indices: np.ndarray
    scores: np.ndarray

    def __post_init__(self) -> None:
        if self.indices.shape != self.scores.shape or self.indices.ndim != 2:
            raise ValueError("TopKGraph: indices and scores must both be [N, k]")

    @property
    def n(self) -> int:
        """Number of images N."""
        return int(self.indices.shape[0])

    @property
    def k(self) -> int:
        """Neighbours per image."""
        return int(self.indices.shape[1])

    def truncate(self, k: int) -> TopKGraph:
        """The same graph keeping only the ``k`` best neighbours of every image."""
        return TopKGraph(self.indices[:, :k].copy(), self.scores[:, :k].copy())

    def restrict(self, kept: np.ndarray) -> TopKGraph | None:
        """The exact top-k graph among the images ``kept`` (renumbered 0..len(kept)-1).

        Entries pointing at removed images are dropped and every row is cut to the smallest
        number of surviving entries, which keeps the graph exact. Returns None when fewer than
        two neighbours per image survive (recompute the graph instead).
        """
        kept = np.asarray(kept, np.int64)
        new_id = np.full(self.n, -1, np.int64)
        new_id[kept] = np.arange(kept.size)
        idx = new_id[self.indices[kept]]
        valid = idx >= 0
        k_new = int(valid.sum(axis=1).min()) if kept.size else 0
        if k_new < min(2, kept.size - 1) or k_new == 0:
            return None
        order = np.argsort(~valid, axis=1, kind="stable")[:, :k_new]
        rows = np.arange(kept.size)[:, None]
        return TopKGraph(idx[rows, order], self.scores[kept][rows, order])


def normalize_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """L2-normalise descriptor rows.

    Args:
        descriptors: [N, D] real array.

    Returns:
        [N, D] float32, unit rows; all-zero rows stay zero.

    Raises:
        InputError: the array is not 2-D or holds NaN/inf.
    """
    x = np.asarray(descriptors)
    if x.ndim != 2:
        raise InputError(f"descriptors must be a 2-D [N, D] array, got shape {x.shape}")
    x = x.astype(np.float32, copy=True)
    if not np.isfinite(x).all():
        raise InputError("descriptors contain NaN or inf values; re-run the embed stage")
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    np.divide(x, norms, out=x, where=norms > 0)
    return x


def similarity_matrix(descriptors: np.ndarray, block_size: int = 2048) -> np.ndarray:
    """Dense cosine similarity matrix M.

    Args:
        descriptors: [N, D] descriptors (normalised here).
        block_size: rows computed per block.

    Returns:
        [N, N] float32 symmetric, clipped to [-1, 1]; the diagonal is 1 (0 for zero rows).
    """
    x = normalize_descriptors(descriptors)
    n = x.shape[0]
    out = np.empty((n, n), np.float32)
    for start in range(0, n, block_size):
        stop = min(n, start + block_size)
        np.matmul(x[start:stop], x.T, out=out[start:stop])
    np.clip(out, -1.0, 1.0, out=out)
    return out


def _topk_rows(block: np.ndarray, row_ids: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-k of each row of ``block`` (a [B, N] slice of M), excluding the row's own image."""
    block[np.arange(block.shape[0]), row_ids] = -np.inf
    part = np.argpartition(-block, k - 1, axis=1)[:, :k]
    rows = np.arange(block.shape[0])[:, None]
    vals = block[rows, part]
    # Sort by decreasing score, ties by increasing index (deterministic).
    order = np.lexsort((part, -vals), axis=1)
    return part[rows, order].astype(np.int64), vals[rows, order].astype(np.float32)


def topk_graph(descriptors: np.ndarray, k: int, block_size: int = 1024) -> TopKGraph:
    """Exact top-k cosine neighbour graph, computed block-wise without forming M.

    Working memory is ``block_size x N`` float32 plus the [N, k] output.

    Args:
        descriptors: [N, D] descriptors (normalised here).
        k: neighbours per image, 1 <= k <= N - 1.
        block_size: rows per block.
    """
    x = normalize_descriptors(descriptors)
    n = x.shape[0]
    if not 1 <= k <= n - 1:
        raise ValueError(f"topk_graph: k must be in [1, N-1] = [1, {n - 1}], got {k}")
    indices = np.empty((n, k), np.int64)
    scores = np.empty((n, k), np.float32)
    for start in range(0, n, block_size):
        stop = min(n, start + block_size)
        block = x[start:stop] @ x.T
        np.clip(block, -1.0, 1.0, out=block)
        indices[start:stop], scores[start:stop] = _topk_rows(block, np.arange(start, stop), k)
    return TopKGraph(indices, scores)


def topk_from_matrix(similarity: np.ndarray, k: int, block_size: int = 2048) -> TopKGraph:
    """Exact top-k neighbour graph of a dense [N, N] similarity matrix (self excluded)."""
    n = similarity.shape[0]
    if not 1 <= k <= n - 1:
        raise ValueError(f"topk_from_matrix: k must be in [1, N-1] = [1, {n - 1}], got {k}")
    indices = np.empty((n, k), np.int64)
    scores = np.empty((n, k), np.float32)
    for start in range(0, n, block_size):
        stop = min(n, start + block_size)
        block = np.array(similarity[start:stop], dtype=np.float32)
        indices[start:stop], scores[start:stop] = _topk_rows(block, np.arange(start, stop), k)
    return TopKGraph(indices, scores)


def row_medians(descriptors: np.ndarray, block_size: int = 1024) -> np.ndarray:
    """Median cosine similarity of every image to all *other* images, block-wise.

    Returns:
        [N] float64 medians (0 for N = 1).
    """
    x = normalize_descriptors(descriptors)
    n = x.shape[0]
    out = np.zeros(n, np.float64)
    if n < 2:
        return out
    for start in range(0, n, block_size):
        stop = min(n, start + block_size)
        block = x[start:stop] @ x.T
        block[np.arange(stop - start), np.arange(start, stop)] = np.nan
        out[start:stop] = np.nanmedian(block, axis=1)
    return out


def choose_representation(n: int, dense_max_n: int) -> Representation:
    """``"dense"`` when N <= dense_max_n (M held in memory: 4 N^2 bytes), else ``"sparse"``."""
    return "dense" if n <= dense_max_n else "sparse"
