"""Segment ejection moves a foreign block out of the middle of the path."""

from __future__ import annotations

import numpy as np

from merg3r_flow.ordering.eject import eject_segments
from merg3r_flow.ordering.oracle import DenseSimilarity
from merg3r_flow.ordering.path import path_weight
from merg3r_flow.ordering.similarity import topk_from_matrix


def _chain_with_block(n_scene: int = 12, n_block: int = 4) -> np.ndarray:
    """Similarity of a chain 0..n_scene-1 (1.0 for neighbours, decaying) and a block of images
    that are similar among themselves but barely to the chain."""
    n = n_scene + n_block
    m = np.full((n, n), 0.05)
    for i in range(n_scene):
        for j in range(n_scene):
            m[i, j] = max(0.05, 1.0 - 0.3 * abs(i - j))
    blk = np.arange(n_scene, n)
    m[np.ix_(blk, blk)] = 0.8
    np.fill_diagonal(m, 1.0)
    return m


def test_block_in_the_middle_is_moved_to_an_end() -> None:
    m = _chain_with_block()
    sim = DenseSimilarity(m)
    graph = topk_from_matrix(m, 5)
    start = np.array([0, 1, 2, 3, 4, 5, 12, 13, 14, 15, 6, 7, 8, 9, 10, 11])
    new, moves = eject_segments(start, sim, graph)
    assert moves >= 1
    assert sorted(new.tolist()) == list(range(16))
    assert path_weight(new, sim) > path_weight(start, sim) + 0.5
    block_pos = sorted(int(np.flatnonzero(new == b)[0]) for b in range(12, 16))
    assert block_pos in ([0, 1, 2, 3], [12, 13, 14, 15])


def test_optimal_path_is_left_alone() -> None:
    m = _chain_with_block()
    sim = DenseSimilarity(m)
    best = np.array([*range(12), 12, 13, 14, 15])
    new, moves = eject_segments(best, sim, topk_from_matrix(m, 5))
    assert moves == 0 and new.tolist() == best.tolist()
