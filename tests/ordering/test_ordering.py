"""Similarity, path heuristic vs brute force, bounds, outliers and the order engine."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from merg3r_flow.errors import InputError
from merg3r_flow.ordering import (
    DescriptorSimilarity,
    OrderOptions,
    OutlierOptions,
    TopKGraph,
    detect_outliers,
    order_from_similarity,
    order_images,
    path_upper_bound,
    similarity_matrix,
    solve_path,
    topk_graph,
)
from merg3r_flow.ordering.similarity import topk_from_matrix
from merg3r_flow.ordering.synthetic import trajectory_descriptors


def _random_unit(n: int, d: int, seed: int) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, d))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _brute_force(m: np.ndarray) -> float:
    n = m.shape[0]
    perms = np.array(list(itertools.permutations(range(n))), np.int64)
    return float(m[perms[:, :-1], perms[:, 1:]].sum(axis=1).max())


def test_similarity_matrix_and_topk_agree():
    x = _random_unit(300, 8, 0)
    m = similarity_matrix(x, block_size=64)
    assert np.allclose(m, x @ x.T, atol=1e-5)
    g = topk_graph(x, 7, block_size=50)
    g2 = topk_from_matrix(m, 7)
    ref = np.argsort(-(m - 3 * np.eye(300)), axis=1)[:, :7]
    assert np.array_equal(np.sort(g.indices, 1), np.sort(ref, 1))
    assert np.array_equal(g.indices, g2.indices)
    assert (np.diff(g.scores, axis=1) <= 1e-7).all()


def test_exact_solver_matches_brute_force_and_heuristic_is_close():
    ratios = []
    for n in range(3, 10):
        for seed in range(6):
            m = _random_unit(n, 3, 100 * n + seed) @ _random_unit(n, 3, 100 * n + seed).T
            opt = _brute_force(m)
            assert solve_path(m, exact_max_n=12).weight == pytest.approx(opt, abs=1e-9)
            heur = solve_path(m, k=n - 1, exact_max_n=0)
            assert sorted(heur.path.tolist()) == list(range(n))
            assert heur.weight <= opt + 1e-9
            assert heur.weight >= heur.construction_weight - 1e-12
            ratios.append((heur.weight - m.min() * (n - 1)) / (opt - m.min() * (n - 1)))
            b = path_upper_bound(m, k=n - 1)
            assert b.degree >= opt - 1e-9 and b.spanning_tree >= opt - 1e-9
            b2 = path_upper_bound(m, k=2, iterations=20)
            assert b2.best >= opt - 1e-9
    assert np.mean(ratios) > 0.97 and min(ratios) > 0.8


def test_heuristic_recovers_trajectory_order():
    x, rank = trajectory_descriptors(600, seed=2)
    res = order_images(x, OrderOptions(outliers=False))
    true_pos = rank[res.path]
    # consecutive images of the path are close on the true walk (a random order gives ~200)
    steps = np.abs(np.diff(true_pos))
    assert np.median(steps) <= 3 and np.mean(steps <= 10) > 0.7
    assert res.path_weight <= res.upper_bound
    assert res.gap < 0.01
    assert res.path_weight >= res.construction_weight


def test_dense_sparse_and_graph_representations():
    x, _ = trajectory_descriptors(400, seed=4)
    dense = order_images(x, OrderOptions(outliers=False))
    sparse = order_images(x, OrderOptions(outliers=False, dense_max_n=100))
    assert dense.representation == "dense" and sparse.representation == "sparse"
    assert sparse.path_weight == pytest.approx(dense.path_weight, rel=1e-3)
    assert sparse.upper_bound >= dense.path_weight - 1e-6
    g = topk_graph(x, 10)
    from_graph = order_from_similarity(g, OrderOptions(outliers=False))
    assert from_graph.representation == "graph"
    assert from_graph.path_weight <= dense.upper_bound + 1e-6
    # unlisted pairs count as -1 there, so its (lower-bound) weight is a little lower
    assert from_graph.path_weight >= 0.9 * dense.path_weight
    from_m = order_from_similarity(x @ x.T, OrderOptions(outliers=False))
    assert np.array_equal(from_m.path, dense.path)


def test_deterministic_and_result_fields():
    x, _ = trajectory_descriptors(300, seed=5)
    a = order_images(x, OrderOptions(seed=3))
    b = order_images(x, OrderOptions(seed=3))
    assert np.array_equal(a.path, b.path)
    assert np.isnan(a.similarity_to_next[-1])
    assert np.nansum(a.similarity_to_next) == pytest.approx(a.path_weight)
    m = x @ x.T
    assert a.similarity_to_next[0] == pytest.approx(m[a.path[0], a.path[1]], abs=1e-5)


def test_outliers_distractors_group_and_blank():
    x, _ = trajectory_descriptors(500, seed=6)
    rng = np.random.default_rng(0)
    singles = _random_unit(6, x.shape[1], 9)
    group = np.tile(_random_unit(1, x.shape[1], 10), (8, 1)) + 0.02 * rng.normal(size=(8, 64))
    allx = np.vstack([x, singles, group, np.zeros((1, 64))]).astype(np.float32)
    # at the default contrast (0.25, conservative) a subset of them, and no scene image
    default = set(order_images(allx).outliers.tolist())
    assert allx.shape[0] - 1 in default and default <= set(range(500, allx.shape[0]))
    res = order_images(allx, OrderOptions(outlier=OutlierOptions(min_contrast=0.5)))
    expected = set(range(500, allx.shape[0]))
    assert set(res.outliers.tolist()) == expected
    assert len(res.outlier_reasons) == len(expected)
    assert res.outlier_reasons[-1] == "zero descriptor"
    assert any(r.startswith("detached group of 8") for r in res.outlier_reasons)
    assert sorted(res.path.tolist()) == list(range(500))
    clean = detect_outliers(x @ x.T)
    assert clean.indices.size == 0  # no false positives on a clean trajectory


def test_no_outlier_detection_in_small_scenes():
    """Below ``min_images`` (32) only all-zero descriptors are removed: a dissimilar view of a
    small scene stays; the same view among 42 images is removed."""
    for n, expected in ((20, [21]), (40, [40, 41])):
        x, _ = trajectory_descriptors(n, seed=13)
        allx = np.vstack([x, _random_unit(1, x.shape[1], 14), np.zeros((1, x.shape[1]))])
        zero = np.zeros(n + 2, bool)
        zero[-1] = True
        res = detect_outliers(allx @ allx.T, zero_rows=zero)
        assert res.indices.tolist() == expected


def test_large_detached_group():
    """Two unrelated trajectories of similar size (two places in one folder): by default both
    stay in the sequence (the geometric stages decide); with ``group_max_fraction=0.5`` the
    smaller is reported as one detached group, naming the size of the largest."""
    a, _ = trajectory_descriptors(120, seed=11)
    b, _ = trajectory_descriptors(100, seed=12)
    half = OrderOptions(outlier=OutlierOptions(group_max_fraction=0.5))
    res = order_images(np.vstack([a, b]), half)
    assert res.outliers.tolist() == list(range(120, 220))
    assert all(
        r.startswith("detached group of 100 image(s), not linked to the largest group (120")
        for r in res.outlier_reasons
    )
    assert sorted(res.path.tolist()) == list(range(120))
    kept = order_images(np.vstack([a, b]))
    assert kept.outliers.size == 0 and sorted(kept.path.tolist()) == list(range(220))


def test_small_and_invalid_inputs():
    one = order_images(np.ones((1, 4), np.float32))
    assert one.path.tolist() == [0] and one.path_weight == 0.0
    two = order_images(_random_unit(2, 4, 1))
    assert sorted(two.path.tolist()) == [0, 1] and two.exact
    with pytest.raises(InputError):
        order_images(np.zeros((0, 4)))
    with pytest.raises(InputError):
        order_images(np.full((3, 4), np.nan))
    with pytest.raises(InputError):
        order_from_similarity(np.ones((3, 4)))


def test_descriptor_similarity_pairs():
    x = _random_unit(50, 6, 3)
    s = DescriptorSimilarity(x)
    i, j = np.arange(10), np.arange(10, 20)
    assert np.allclose(s.pairs(i, j), np.sum(x[i] * x[j], axis=1), atol=1e-6)
    assert isinstance(s.neighbours(5), TopKGraph)
