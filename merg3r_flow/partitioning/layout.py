"""Window layout over a sequence of N items: S windows of at most T items, consecutive windows
sharing exactly O items.

If N <= T there is one window with everything. Otherwise S = ceil((N - O) / (T - O)) windows
(the fewest possible), with sizes as equal as possible: the S sizes sum to N + (S - 1) O and
differ by at most one (larger ones first), so no window is tiny (the last window is never
shorter than floor((N + (S-1) O) / S) >= O + 1). Window s starts at start_{s-1} + size_{s-1} - O.
"""

from __future__ import annotations

import numpy as np


def window_layout(n: int, subset_size: int, overlap: int) -> list[tuple[int, int]]:
    """[(start, size)] of the windows over a sequence of n items (see module docstring)."""
    if n <= subset_size:
        return [(0, n)]
    step = subset_size - overlap
    s = -(-(n - overlap) // step)
    total = n + (s - 1) * overlap
    base, extra = divmod(total, s)
    sizes = [base + 1 if i < extra else base for i in range(s)]
    out, start = [], 0
    for size in sizes:
        out.append((start, size))
        start += size - overlap
    return out


def windows(sequence: np.ndarray, subset_size: int, overlap: int) -> list[np.ndarray]:
    """The windows of ``sequence`` as arrays of its items."""
    seq = np.asarray(sequence)
    return [seq[a : a + b] for a, b in window_layout(seq.size, subset_size, overlap)]
