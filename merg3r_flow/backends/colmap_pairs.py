"""Which image pairs the ``colmap`` backend matches inside one subset.

An interleaved subset holds every K-th image of the pseudo-video, so neighbours along the
subset order are not visual neighbours (and for internet photos the descriptor order is weak
anyway): the pairs either cover everything (``exhaustive``) or follow the global-descriptor
similarity of the subset's own images (``retrieval``: each image with its ``k`` most similar
images of the subset). ``window`` (a window along the subset order plus 2^k jumps) remains for
subsets that really are video segments (``partition --strategy sliding``).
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


def retrieval_pairs(descriptors: np.ndarray, k: int) -> np.ndarray:
    """[P, 2] int64 pairs (i, j), i < j: every image with its ``k`` most similar other images.

    Args:
        descriptors: [T, D] global descriptors (cosine similarity; need not be normalised).
        k: partners chosen per image (an image may get more, chosen by others); ``k >= T - 1``
            gives every pair.

    Returns:
        Unique pairs sorted by (i, j); ties broken by the lower index.
    """
    d = np.asarray(descriptors, np.float64)
    t = d.shape[0]
    if t < 2:
        return np.zeros((0, 2), np.int64)
    if k >= t - 1:
        return exhaustive_pairs(t)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    d = d / np.where(norm > 0, norm, 1.0)
    sim = d @ d.T
    np.fill_diagonal(sim, -np.inf)
    # stable sort on the negated similarity: equal scores keep index order
    nearest = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    i = np.repeat(np.arange(t, dtype=np.int64), k)
    j = nearest.reshape(-1).astype(np.int64)
    pairs = np.stack([np.minimum(i, j), np.maximum(i, j)], axis=1)
    return np.unique(pairs, axis=0).reshape(-1, 2)


def select_pairs(
    t: int,
    pairing: str,
    exhaustive_max_images: int,
    window: int,
    descriptors: np.ndarray | None = None,
    retrieval_k: int = 20,
) -> np.ndarray:
    """[P, 2] the pairs to match for ``pairing``.

    ``exhaustive``: all; ``window``: along the subset order; ``retrieval``: descriptor k-NN
    (``descriptors`` [T, D] required); ``auto``: all when ``t <= exhaustive_max_images``, else
    retrieval (all when the subset has no descriptors).
    """
    if pairing == "exhaustive" or (pairing == "auto" and t <= exhaustive_max_images):
        return exhaustive_pairs(t)
    if pairing == "window":
        return window_pairs(t, window)
    if pairing in ("retrieval", "auto"):
        if descriptors is None:
            if pairing == "auto":
                return exhaustive_pairs(t)
            raise ValueError("select_pairs: retrieval pairing needs the subset's descriptors")
        if len(descriptors) != t:
            raise ValueError(
                f"select_pairs: {len(descriptors)} descriptors for a subset of {t} images"
            )
        return retrieval_pairs(descriptors, retrieval_k)
    raise ValueError(f"select_pairs: unknown pairing {pairing!r}")


def write_pairs_file(path: Path, names: list[str], pairs: np.ndarray) -> None:
    """Write ``pairs`` as COLMAP's match list: one ``name_i name_j`` line per pair."""
    lines = [f"{names[int(i)]} {names[int(j)]}\n" for i, j in pairs]
    Path(path).write_text("".join(lines))
