"""Detached-group labels of the order engine (``OutlierReport.groups``, ``OrderResult.groups``)."""

from __future__ import annotations

import numpy as np

from merg3r_flow.ordering import OrderOptions, OutlierOptions, detect_outliers, order_images

# Some cases below read ``threshold`` as the group threshold: they set min_contrast to the
# default group_contrast (0.5), so that the two thresholds coincide.
from merg3r_flow.ordering.oracle import DenseSimilarity
from merg3r_flow.ordering.synthetic import trajectory_descriptors


def _places(*sizes: int) -> tuple[np.ndarray, np.ndarray]:
    """Unrelated trajectories stacked (one place each): descriptors and each row's place."""
    parts = [trajectory_descriptors(n, seed=21 + p)[0] for p, n in enumerate(sizes)]
    place = np.concatenate([np.full(n, p) for p, n in enumerate(sizes)])
    return np.vstack(parts), place


def _chains(sizes: list[int]) -> np.ndarray:
    """Block-diagonal similarity: each block a chain with similarity exp(-|i - j| / 3)."""
    n = sum(sizes)
    m = np.zeros((n, n))
    start = 0
    for size in sizes:
        i = np.arange(size)
        m[start : start + size, start : start + size] = np.exp(-np.abs(i[:, None] - i) / 3)
        start += size
    return m


def test_unrelated_places_are_labelled_by_size() -> None:
    """Three places of 50, 30 and 40 images: nothing removed (each group is > 5% of N), group 0
    is the largest, then 40, then 30; every place is one group."""
    x, place = _places(50, 30, 40)
    res = order_images(x)
    assert res.outliers.size == 0
    assert res.group_sizes == [50, 40, 30]
    expected = {0: 0, 2: 1, 1: 2}  # place -> group
    assert res.groups.tolist() == [expected[p] for p in place.tolist()]
    # here the max-weight path happens to keep each group contiguous (3 runs); partition does
    # not rely on it (tests/partitioning)
    assert res.group_runs == 3


def test_removed_groups_are_minus_one() -> None:
    """With ``group_max_fraction=0.5`` the smaller places are removed: label -1, the rest 0."""
    x, place = _places(50, 30, 40)
    res = order_images(
        x, OrderOptions(outlier=OutlierOptions(group_max_fraction=0.5, min_contrast=0.5))
    )
    assert res.outliers.tolist() == np.flatnonzero(place > 0).tolist()
    assert res.groups.tolist() == [0 if p == 0 else -1 for p in place.tolist()]
    assert res.group_sizes == [50]


def test_components_linked_beyond_the_top_k_are_one_group() -> None:
    """Two chains whose only link (3, 30) is in neither image's top-3 list: linked at 0.45 (>=
    the threshold) they are one group, at 0.2 two groups (25 and 15)."""
    base = _chains([25, 15])
    for cross, sizes in ((0.45, [40]), (0.2, [25, 15])):
        m = base.copy()
        m[3, 30] = m[30, 3] = cross
        graph = DenseSimilarity(m).neighbours(3)
        assert 30 not in graph.indices[3] and 3 not in graph.indices[30]
        rep = detect_outliers(m, OutlierOptions(k=3, min_contrast=0.5))
        assert rep.indices.size == 0
        assert 0.2 < rep.threshold < 0.45
        assert rep.group_sizes == sizes
        assert rep.groups.tolist() == [0] * 25 + [0 if cross > 0.3 else 1] * 15


def test_linked_detached_components_merge_into_one_group() -> None:
    """Chains of 20, 8 and 8; the two small ones are linked to each other (beyond the top-3),
    not to the largest: one group of 16, labelled 1."""
    m = _chains([20, 8, 8])
    m[22, 33] = m[33, 22] = 0.45
    rep = detect_outliers(m, OutlierOptions(k=3, min_contrast=0.5))
    assert rep.indices.size == 0 and rep.threshold < 0.45
    assert rep.groups.tolist() == [0] * 20 + [1] * 16


def test_isolated_and_zero_images_are_minus_one_and_no_detection_means_one_group() -> None:
    x, _ = trajectory_descriptors(60, seed=6)
    stray = np.random.default_rng(3).normal(size=(1, x.shape[1]))
    allx = np.vstack([x, stray / np.linalg.norm(stray), np.zeros((1, x.shape[1]))])
    res = order_images(allx.astype(np.float32))
    assert res.outliers.tolist() == [60, 61]
    assert res.groups.tolist() == [0] * 60 + [-1, -1]
    off = order_images(allx.astype(np.float32), OrderOptions(outliers=False))
    assert off.outliers.tolist() == [61]  # only the zero descriptor
    assert off.groups.tolist() == [0] * 61 + [-1]
    # fewer than min_images (32): no detection, two places are one group
    small, _ = _places(16, 12)
    res = order_images(small)
    assert res.outliers.size == 0 and res.group_sizes == [28] and res.group_runs == 1


def test_links_from_a_top_k_graph_match_the_dense_ones() -> None:
    """The group links read from a graph's edges equal the block-wise dense ones when the graph
    lists every pair, and read ``missing`` (-1) for pairs it does not list."""
    from merg3r_flow.ordering.oracle import GraphSimilarity
    from merg3r_flow.ordering.outliers import _links
    from merg3r_flow.ordering.similarity import topk_from_matrix

    m = _chains([20, 8, 8])
    m[22, 33] = m[33, 22] = 0.45
    m[2, 25] = m[25, 2] = 0.3
    labels = np.repeat([0, 1, 2], [20, 8, 8])
    alive = np.ones(36, bool)
    alive[5] = False
    full = GraphSimilarity(topk_from_matrix(m, 35))
    for lab in (1, 2):
        dense = _links(DenseSimilarity(m), labels, alive, lab, 3)
        assert np.allclose(_links(full, labels, alive, lab, 3), dense)
    assert _links(DenseSimilarity(m), labels, alive, 1, 3).tolist() == [0.3, -np.inf, 0.45]
    sparse = GraphSimilarity(topk_from_matrix(m, 2))  # the cross pairs are not listed
    assert _links(sparse, labels, alive, 1, 3).tolist() == [-1.0, -np.inf, -1.0]


def test_group_contrast_sets_the_group_threshold_alone() -> None:
    """``group_contrast`` moves only the group threshold: at 0 (the background level) the three
    places link into one group, while the isolation rule (``min_contrast``) removes nothing."""
    x, _place = _places(50, 30, 40)
    res = detect_outliers(x @ x.T, OutlierOptions(group_contrast=0.0))
    assert res.indices.size == 0 and res.group_sizes == [120]
    assert detect_outliers(x @ x.T).group_sizes == [50, 40, 30]
