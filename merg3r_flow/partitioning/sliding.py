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
models, while at stride 2 every subset registered all its frames; the exported model of that
run was still poor (AUC@30 45; BENCHMARKS.md, "N = 2,000"), so the stride stays 1 by default.
Passes of one place share no frame, so ``align`` connects them through the snake's chain and,
where it links subsets by their matches (``align.links``), across passes too.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.partitioning.layout import windows


def snake_sequence(path: np.ndarray, stride: int) -> np.ndarray:
    """[N] the path's items as ``stride`` strided passes, every second one reversed:
    ``path[0::s]``, ``path[1::s][::-1]``, ``path[2::s]``, ... (``stride = 1``: the path)."""
    if stride < 1:
        raise ValueError(f"snake_sequence: stride must be >= 1, got {stride}")
    path = np.asarray(path, np.int64)
    return np.concatenate([path[r::stride][:: 1 - 2 * (r % 2)] for r in range(stride)])


def sliding_members(
    path: np.ndarray, subset_size: int, overlap: int, stride: int = 1
) -> list[np.ndarray]:
    """Member images of each sliding-window subset (see the module docstring)."""
    return [w.copy() for w in windows(snake_sequence(path, stride), subset_size, overlap)]
