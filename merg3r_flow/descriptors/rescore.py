"""Re-scoring of candidate pairs with a mutual-nearest-neighbour (MNN) patch score.

The paper's similarity option: ``score = alpha * cos(global_a, global_b) + (1 - alpha) * mnn``
where ``mnn`` is the fraction of patches of the smaller set whose nearest neighbour (cosine) in
the other image is mutual and at least ``min_cosine`` similar. It is computed only on the top-k
candidate pairs per image. Patch tokens are streamed to a float16 memory map on disk (N x P x C),
so RAM holds only one batch of images.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from merg3r_flow.descriptors.base import PairRescorer
from merg3r_flow.imageio import load_rgb


def mnn_patch_score(a: np.ndarray, b: np.ndarray, min_cosine: float = 0.0) -> float:
    """Fraction of mutual nearest-neighbour patch pairs between two token sets.

    Args:
        a: float32 [Pa, C] unit-norm tokens; b: float32 [Pb, C] unit-norm tokens.
        min_cosine: pairs below this cosine do not count.
    Returns:
        |MNN pairs with cosine >= min_cosine| / min(Pa, Pb), in [0, 1].
    """
    if len(a) == 0 or len(b) == 0:
        return 0.0
    s = a.astype(np.float32) @ b.astype(np.float32).T
    ab = s.argmax(1)
    ba = s.argmax(0)
    mutual = ba[ab] == np.arange(len(a))
    good = mutual & (s[np.arange(len(a)), ab] >= min_cosine)
    return float(good.sum()) / float(min(len(a), len(b)))


def rescore_candidates(
    paths: Sequence[Path | str],
    neighbors: np.ndarray,
    global_sim: np.ndarray,
    backend: PairRescorer,
    alpha: float = 0.7,
    batch_size: int = 16,
    min_cosine: float = 0.0,
    cache_dir: Path | str | None = None,
    max_side: int | None = 1024,
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """Blend global cosine and MNN patch score on candidate pairs.

    Args:
        paths: N image files, in descriptor order.
        neighbors: int [N, k] candidate partner indices per image (-1 = none).
        global_sim: float [N, k] cosine similarity of each candidate pair.
        backend: provides ``tokens(images) -> [B, P, C]`` unit-norm patch tokens.
        alpha: weight of the global cosine (the official script uses 0.7).
        cache_dir: folder for the temporary token memory map (a temp folder when None).
    Returns:
        float32 [N, k] blended scores (NaN where ``neighbors`` is -1).
    """
    n = len(paths)
    neighbors = np.asarray(neighbors)
    if n == 0:
        return np.zeros(neighbors.shape, np.float32)
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
        store: np.ndarray = np.zeros((0, 0, 0), np.float16)
        for start in range(0, n, batch_size):
            imgs = [load_rgb(p, max_side=max_side) for p in paths[start : start + batch_size]]
            tok = backend.tokens(imgs)
            if start == 0:
                store = np.lib.format.open_memmap(
                    Path(tmp) / "tokens.npy",
                    mode="w+",
                    dtype=np.float16,
                    shape=(n, tok.shape[1], tok.shape[2]),
                )
            store[start : start + len(imgs)] = tok.astype(np.float16)
            if progress is not None:
                progress(min(start + batch_size, n), n)
        out = np.full(neighbors.shape, np.nan, np.float32)
        for i in range(n):
            ti = np.asarray(store[i], np.float32)
            for j_pos, j in enumerate(neighbors[i]):
                if j < 0:
                    continue
                m = mnn_patch_score(ti, np.asarray(store[j], np.float32), min_cosine)
                out[i, j_pos] = alpha * float(global_sim[i, j_pos]) + (1.0 - alpha) * m
        del store
    return out
