"""Refined interleaving for long sequences (paper, supplementary material), made complete.

The interleaved sequence P~ is built by walks along the path P* instead of a fixed stride:

- A walk starts at the first image of P* not yet placed and places it.
- From the last placed image p (the reference), with m = median similarity of p to all other
  images, it scans forward over the *unplaced* images after p, at most ``lookahead`` of them,
  and places the first one whose similarity s to p lies in the band
  [min(0.5 m, 0.95 m), max(0.5 m, 0.95 m)]; that image becomes the reference. If none of the
  scanned images is in the band, the scanned image closest to the band is placed (ties: the
  earliest).
- A walk ends when no unplaced image follows the reference; the next walk starts at the first
  unplaced image. Walks are repeated until every image is placed, so P~ is a permutation of P*
  (complete) and the result depends only on P* and the similarities (deterministic).

The subsets are then the windows of P~ under the layout of :mod:`.layout`, exactly as for plain
interleaving, so the size, overlap and connectivity properties are the same. ``lookahead``
defaults to 2 K, K the number of subsets (the plain stride).
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.graphs import UnionFind
from merg3r_flow.ordering.oracle import Similarity
from merg3r_flow.partitioning.layout import window_layout, windows


def refined_sequence(path: np.ndarray, sim: Similarity, lookahead: int) -> np.ndarray:
    """[N] int64 path positions of the refined interleaved sequence (see module docstring)."""
    path = np.asarray(path, np.int64)
    n = path.size
    # find(q): smallest unplaced position >= q (n = none); placing p merges it into p + 1.
    free = UnionFind(n + 1)
    find = free.find

    out: list[int] = []
    medians: dict[int, float] = {}
    while len(out) < n:
        ref = find(0)
        free.union(ref, ref + 1)
        out.append(ref)
        while True:
            first = find(ref + 1)
            if first >= n:
                break
            cand = []
            q = first
            while q < n and len(cand) < lookahead:
                cand.append(q)
                q = find(q + 1)
            img = int(path[ref])
            if img not in medians:
                medians[img] = sim.median(img)
            m = medians[img]
            lo, hi = sorted((0.5 * m, 0.95 * m))
            s = sim.pairs(np.full(len(cand), img), path[np.asarray(cand)])
            inside = np.flatnonzero((s >= lo) & (s <= hi))
            if inside.size:
                pick = cand[int(inside[0])]
            else:
                dist = np.maximum(lo - s, s - hi)
                pick = cand[int(np.argmin(dist))]
            free.union(pick, pick + 1)
            out.append(pick)
            ref = pick
    return np.asarray(out, np.int64)


def refined_members(
    path: np.ndarray, sim: Similarity, subset_size: int, overlap: int, lookahead: int | None
) -> list[np.ndarray]:
    """Member images of each refined-interleaved subset."""
    path = np.asarray(path, np.int64)
    layout = window_layout(path.size, subset_size, overlap)
    if len(layout) == 1:
        return [path.copy()]
    la = lookahead if lookahead is not None else 2 * len(layout)
    seq = refined_sequence(path, sim, max(1, la))
    return [path[w] for w in windows(seq, subset_size, overlap)]
