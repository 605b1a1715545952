"""Which image pairs the ``colmap`` backend matches: all of them, or likely ones along the order.

Subsets come out of ``partition`` in an order where neighbours tend to overlap (the ordering
stage chains similar images), so a window along that order plus a few exponentially spaced
long-range pairs (for loop closure) covers the likely pairs at a cost linear in T.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def exhaustive_pairs(t: int) -> np.ndarray:
    """[P, 2] int64 every pair (i, j), i < j, of ``t`` images (P = t (t - 1) / 2)."""
    i, j = np.triu_indices(max(t, 0), k=1)
    return np.stack([i, j], axis=1).astype(np.int64)


def window_pairs(t: int, window: int, long_range: bool = True) -> np.ndarray:
    """[P, 2] int64 pairs (i, j), i < j, of images close along the subset order.

    Args:
        t: number of images.
        window: pair each image with the next ``window`` images (``j - i <= window``).
        long_range: also pair ``i`` with ``i + 2**k`` for every ``2**k > window`` (a few
            long-range pairs per image, so a loop in the order can close).

    Returns:
        Unique pairs sorted by (i, j).
    """
    if window < 1:
        raise ValueError(f"window_pairs: window must be >= 1, got {window}")
    offsets = list(range(1, window + 1))
    if long_range:
        step = 1
        while step < t:
            if step > window:
                offsets.append(step)
            step *= 2
    rows = []
    for d in offsets:
        i = np.arange(max(t - d, 0), dtype=np.int64)
        rows.append(np.stack([i, i + d], axis=1))
    if not rows:
        return np.zeros((0, 2), np.int64)
    pairs = np.unique(np.concatenate(rows, axis=0), axis=0)
    return pairs.reshape(-1, 2)


def select_pairs(t: int, pairing: str, exhaustive_max_images: int, window: int) -> np.ndarray:
    """[P, 2] the pairs to match for ``pairing`` = ``exhaustive`` | ``window`` | ``auto``
    (``auto``: exhaustive when ``t <= exhaustive_max_images``, else a window)."""
    if pairing == "exhaustive" or (pairing == "auto" and t <= exhaustive_max_images):
        return exhaustive_pairs(t)
    if pairing in ("window", "auto"):
        return window_pairs(t, window)
    raise ValueError(f"select_pairs: unknown pairing {pairing!r}")


def write_pairs_file(path: Path, names: list[str], pairs: np.ndarray) -> None:
    """Write ``pairs`` as COLMAP's match list: one ``name_i name_j`` line per pair."""
    lines = [f"{names[int(i)]} {names[int(j)]}\n" for i, j in pairs]
    Path(path).write_text("".join(lines))
