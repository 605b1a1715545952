"""Synthetic descriptors with a known trajectory order, for tests and benchmarks."""

from __future__ import annotations

import numpy as np


def trajectory_descriptors(
    n: int, dim: int = 64, noise: float = 0.05, frequency: float = 0.15, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Descriptors that vary smoothly along a random 3D walk, shuffled.

    The camera walks with unit Gaussian steps; descriptor = random Fourier features
    cos(W p + b) of its position p (frequencies ``frequency``), plus Gaussian ``noise``,
    L2-normalised.

    Returns:
        (descriptors [n, dim] float32 in shuffled order, true_rank [n] int64: the walk step of
        every row, so ``argsort(true_rank)`` is the true order).
    """
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    w = rng.normal(scale=frequency, size=(3, dim))
    b = rng.uniform(0, 2 * np.pi, size=dim)
    x = np.cos(pos @ w + b) + noise * rng.normal(size=(n, dim))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    perm = rng.permutation(n)
    return x[perm].astype(np.float32), perm.astype(np.int64)
