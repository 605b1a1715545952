"""Sliding-window partition: contiguous stretches of the pseudo-video (VGGT-Long style), or of a
snake through ``stride`` strided passes of it.

Subset s is window s of a sequence under the balanced window layout of :mod:`.layout`:
consecutive subsets share exactly O images (the last O of one are the first O of the next);
N <= T gives one subset. With ``stride = 1`` the sequence is the path itself. With ``stride = s
> 1`` it is the snake ``path[0::s] + reversed(path[1::s]) + path[2::s] + ...``: every pass runs
along the whole path at stride s, and each pass starts where the previous one ended (the
direction alternates), so a window holds about s T consecutive path positions at stride s
(s times the stretch of a contiguous subset; the subset straddling two passes holds both ends
of one place). Where frames are dense, a classical backend's mapper may need that longer
baseline: on a 2,000-frame walk contiguous subsets of 100 frames facing a wall split into many
models, and at stride 2 the five checked subsets mapped whole and right (BENCHMARKS.md,
"N = 2,000"); not yet measured end to end, so the stride stays 1 by default. Passes of one
place share
no frame, so ``align`` connects them through the snake's chain and, where it links subsets by
their matches (``align.links``), across passes too.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.partitioning.layout import windows


def snake_sequence(path: np.ndarray, stride: int) -> np.ndarray:
    """[N] the path's items as ``stride`` strided passes, every second one reversed:
    ``path[0::s]``, ``path[1::s][::-1]``, ``path[2::s]``, ... (``stride = 1``: the path)."""
    path = np.asarray(path, np.int64)
    if stride < 1:
        raise ValueError(f"snake_sequence: stride must be >= 1, got {stride}")
    passes = [path[r::stride] if r % 2 == 0 else path[r::stride][::-1] for r in range(stride)]
    return np.concatenate(passes) if passes else path.copy()


def sliding_members(
    path: np.ndarray, subset_size: int, overlap: int, stride: int = 1
) -> list[np.ndarray]:
    """Member images of each sliding-window subset (see the module docstring)."""
    seq = snake_sequence(np.asarray(path, np.int64), stride)
    return [w.copy() for w in windows(seq, subset_size, overlap)]
