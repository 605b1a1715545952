"""Sliding-window partition: contiguous stretches of the pseudo-video (VGGT-Long style), or
stretches of ``stride`` strided passes of it.

With ``stride = 1`` subset s is window s of the path under the balanced window layout of
:mod:`.layout`: consecutive subsets share exactly O images (the last O of one are the first O
of the next); N <= T gives one subset.

With ``stride = s > 1`` the path is walked in s passes, ``path[0::s]``, ``path[1::s]`` reversed,
``path[2::s]``, ... (:func:`strided_passes`: each pass starts where the previous one ended, the
direction alternates), and each pass is laid out in windows of its own; the first window of a
pass begins with the last O images of the pass before, so consecutive subsets still share
exactly O images and the subset graph is one chain through all passes. Every subset then holds
about s T path positions at stride s: s times the stretch of a contiguous subset, also where
two passes meet (there, O images of the ending pass and T - O of the next, interleaved over the
same place; one window laid over the concatenated passes would instead give the subset at the
turn a contiguous stretch, no longer than a stride-1 subset). Sizes are balanced within a pass
(they differ by at most one there) and every subset holds more than O images. Where a pass
is shorter than T (N < s T), one layout runs over the passes joined end to end instead.

Where frames are dense, a classical backend's mapper may need that longer baseline: on a
2,000-frame walk contiguous subsets of 100 frames facing a wall split into many models, while
at stride 2 every subset registered all its frames (BENCHMARKS.md, "N = 2,000"); the
``partition`` stage chooses the stride from the measured frame density by default
(:mod:`.density`). Passes over one place share no frame but at their turn, so ``align``
connects them through that chain and, where it links subsets by their matches
(``align.links``), across passes too.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.partitioning.layout import windows


def strided_passes(path: np.ndarray, stride: int) -> list[np.ndarray]:
    """The path's items as ``stride`` strided passes, every second one reversed:
    ``[path[0::s], path[1::s][::-1], path[2::s], ...]`` (``stride = 1``: ``[path]``); passes
    left empty by a path shorter than the stride are omitted."""
    if stride < 1:
        raise ValueError(f"strided_passes: stride must be >= 1, got {stride}")
    path = np.asarray(path, np.int64)
    passes = [path[r::stride][:: 1 - 2 * (r % 2)] for r in range(stride)]
    return [p for p in passes if p.size]


def sliding_members(
    path: np.ndarray, subset_size: int, overlap: int, stride: int = 1
) -> list[np.ndarray]:
    """Member images of each sliding-window subset, in chain order (module docstring)."""
    path = np.asarray(path, np.int64)
    if path.size <= subset_size:
        return [path.copy()]
    passes = strided_passes(path, stride)
    if min(run.size for run in passes) < subset_size:  # short passes: one layout over them all
        return [w.copy() for w in windows(np.concatenate(passes), subset_size, overlap)]
    out: list[np.ndarray] = []
    for run in passes:
        sequence = run if not out else np.concatenate([out[-1][-overlap:], run])
        out.extend(w.copy() for w in windows(sequence, subset_size, overlap))
    return out
