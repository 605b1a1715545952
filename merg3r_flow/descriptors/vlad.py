"""VLAD aggregation of local descriptors: a seeded k-means codebook and the VLAD vector.

Shared by ``aliked-vlad`` (its own ALIKED features) and ``local-vlad`` (the local features that
``embed`` extracts once for every stage).
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.descriptors.base import l2_normalize, signed_sqrt


def kmeans(x: np.ndarray, k: int, iterations: int, seed: int) -> np.ndarray:
    """Deterministic k-means (k-means++ seeding, Lloyd updates, squared Euclidean distance).

    Args:
        x: float32 [M, C] samples, M >= k.
    Returns:
        float32 [k, C] centroids; an emptied cluster is re-seeded at the farthest sample.
    """
    rng = np.random.default_rng(seed)
    x = np.asarray(x, np.float32)
    m = x.shape[0]
    centers = np.empty((k, x.shape[1]), np.float32)
    centers[0] = x[rng.integers(m)]
    d2 = ((x - centers[0]) ** 2).sum(1)
    for j in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(m, 1.0 / m)
        centers[j] = x[rng.choice(m, p=p)]
        d2 = np.minimum(d2, ((x - centers[j]) ** 2).sum(1))
    x2 = (x**2).sum(1)
    for _ in range(iterations):
        dist = x2[:, None] - 2.0 * x @ centers.T + (centers**2).sum(1)[None]
        assign = dist.argmin(1)
        for j in range(k):
            members = x[assign == j]
            if len(members):
                centers[j] = members.mean(0)
            else:
                centers[j] = x[dist.min(1).argmax()]
    return centers


def vlad(descriptors: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """VLAD vector of local descriptors.

    Args:
        descriptors: float32 [M, C] local descriptors of one image (M may be 0).
        codebook: float32 [K, C] centroids.
    Returns:
        float32 [K * C], intra-normalised after signed square root, then L2-normalised.
    """
    k, c = codebook.shape
    if len(descriptors) == 0:
        return np.zeros(k * c, np.float32)
    dist = -2.0 * descriptors @ codebook.T + (codebook**2).sum(1)[None]
    assign = dist.argmin(1)
    res = np.zeros((k, c), np.float32)
    np.add.at(res, assign, descriptors - codebook[assign])
    res = l2_normalize(signed_sqrt(res), axis=1)
    return l2_normalize(res.reshape(-1))
