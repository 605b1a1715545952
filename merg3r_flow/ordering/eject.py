"""Segment ejection: close a gap in the path by moving the segment inside it to an end.

A block of images that belongs elsewhere (distractors from another scene, a detour) often sits
inside the path between two images ``a`` and ``c`` that are similar to each other. Moving the
block ``S = path[i+1 : j]`` to either end of the path (in either orientation) changes the weight
by ``w(a, c) + w(end, S_end) - w(a, S_first) - w(S_last, c)``; 2-opt and Or-opt (segments of at
most 3) cannot make this move, since each of its halves alone loses weight. Candidates pair each
image with its top-k neighbours, so a sweep costs O(N k) plus O(N) per applied move; every
applied move strictly increases the weight, so the search terminates.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.ordering.oracle import Similarity
from merg3r_flow.ordering.similarity import TopKGraph

_EPS = 1e-9


def _best_end(path: list[int], seg: list[int], pair: object) -> tuple[float, bool, bool]:
    """Best gain of attaching ``seg`` at an end: (gain, at_start, reversed)."""
    w = pair  # type: ignore[assignment]
    first, last = path[0], path[-1]
    options = [
        (w(seg[-1], first), True, False),  # seg + path
        (w(seg[0], first), True, True),  # reversed(seg) + path
        (w(last, seg[0]), False, False),  # path + seg
        (w(last, seg[-1]), False, True),  # path + reversed(seg)
    ]
    return max(options, key=lambda o: o[0])


def eject_segments(
    path: np.ndarray, sim: Similarity, graph: TopKGraph, max_moves: int = 10_000
) -> tuple[np.ndarray, int]:
    """Apply improving segment ejections until none is left (or ``max_moves``).

    Args:
        path: [N] image indices in path order.
        sim: pairwise similarities (``sim.pair(i, j)``).
        graph: candidate neighbours (top-k lists) of every image.
        max_moves: stop after this many moves.

    Returns:
        (new [N] path, number of moves applied).
    """
    order = [int(v) for v in path]
    n = len(order)
    if n < 4:
        return np.asarray(order, np.int64), 0
    pair = sim.pair
    neighbours = graph.indices.tolist()
    moves = 0
    improved = True
    while improved and moves < max_moves:
        improved = False
        pos = {v: p for p, v in enumerate(order)}
        for a in list(order):
            i = pos[a]
            for c in neighbours[a]:
                if c < 0 or c == a or c not in pos:
                    continue
                j = pos[c]
                lo, hi = (i, j) if i < j else (j, i)
                if hi - lo < 2 or (lo == 0 and hi == n - 1):
                    continue
                seg = order[lo + 1 : hi]
                rest = order[: lo + 1] + order[hi:]
                left, right = order[lo], order[hi]
                end_gain, at_start, rev = _best_end(rest, seg, pair)
                gain = pair(left, right) + end_gain - pair(left, seg[0]) - pair(seg[-1], right)
                if gain > _EPS:
                    block = seg[::-1] if rev else seg
                    order = block + rest if at_start else rest + block
                    moves += 1
                    improved = True
                    break
            if improved:
                break
    return np.asarray(order, np.int64), moves
