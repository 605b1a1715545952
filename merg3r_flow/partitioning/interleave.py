"""Interleaved partition (the paper's strategy, for any N).

Construction, with P* the path (N images), T the subset size, O the overlap:

1. N <= T: one subset with every image.
2. Otherwise take the window layout of :mod:`.layout` (S = ceil((N - O) / (T - O)) windows of
   balanced sizes, consecutive windows sharing O items) and K = S strided sequences
   P*[r::K], r = 0..K-1. The interleaved sequence P~ is their concatenation,
   P~ = P*[0::K] + P*[1::K] + ... + P*[K-1::K] (for N = K^2 this is the paper's
   P~_i = P*[(i mod K) K + floor(i / K)]). Subset s is window s of P~.

Properties (tested): every image is in a subset; each subset has at most T images;
consecutive subsets share exactly O images, which are O consecutive items of P~; the subset
graph is a chain, hence connected. Coverage: every window has at least ceil(N / K) items (this
needs O >= 1), so it is a tail of one strided sequence r followed by a head of sequence r + 1
that is at least as long as the tail is short; therefore the sorted path positions
q_1 < ... < q_m of any subset satisfy q_1 <= K, q_{j+1} - q_j <= K + 1 and q_m >= N - 1 - K:
every subset samples the whole pseudo-video at stride about K. Within a subset, images are
ordered by path position. N = 2 (and any N <= T) gives one subset without overlap flags.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.partitioning.layout import window_layout, windows


def interleaved_sequence(n: int, k: int) -> np.ndarray:
    """[n] int64 path positions: the concatenation of range(r, n, k) for r = 0..k-1."""
    return np.concatenate([np.arange(r, n, k) for r in range(k)]).astype(np.int64)


def interleave_members(path: np.ndarray, subset_size: int, overlap: int) -> list[np.ndarray]:
    """Member images of each interleaved subset (see module docstring)."""
    path = np.asarray(path, np.int64)
    n = path.size
    layout = window_layout(n, subset_size, overlap)
    if len(layout) == 1:
        return [path.copy()]
    seq = interleaved_sequence(n, len(layout))
    return [path[w] for w in windows(seq, subset_size, overlap)]
