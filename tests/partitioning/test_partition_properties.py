"""Invariants of every partition strategy across many N, T, O, plus exact small cases."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from merg3r_flow.errors import ConfigError
from merg3r_flow.ordering.oracle import DenseSimilarity
from merg3r_flow.ordering.synthetic import trajectory_descriptors
from merg3r_flow.partitioning import PartitionOptions, partition_sequence, window_layout
from merg3r_flow.partitioning.interleave import interleaved_sequence


def _sim(n: int, seed: int = 0) -> DenseSimilarity:
    x, _ = trajectory_descriptors(n, dim=16, seed=seed)
    return DenseSimilarity(x @ x.T)


def _check_invariants(part, path: np.ndarray, t: int, o: int) -> None:
    n = path.size
    members = [set(s.images.tolist()) for s in part.subsets]
    assert set().union(*members) == set(path.tolist())  # every kept image is placed
    for sub in part.subsets:
        assert len(sub) <= t
        assert [e.position for e in sub.entries] == list(range(len(sub)))
        assert len(set(sub.images.tolist())) == len(sub)
    if n <= t:
        assert len(part.subsets) == 1
        assert not part.subsets[0].is_overlap.any()
        return
    assert len(part.subsets) >= 2
    for a, b in itertools.pairwise(members):
        assert len(a & b) == o  # exactly O shared, the same images on both sides
    for s, sub in enumerate(part.subsets):
        neigh = set()
        if s > 0:
            neigh |= members[s - 1]
        if s + 1 < len(members):
            neigh |= members[s + 1]
        expected = [v in neigh for v in sub.images.tolist()]
        assert sub.is_overlap.tolist() == expected
    # no tiny subset: sizes differ by at most one
    sizes = [len(s) for s in part.subsets]
    assert max(sizes) - min(sizes) <= 1
    # connected subset graph (a chain here)
    seen, frontier = {0}, [0]
    while frontier:
        s = frontier.pop()
        for r in range(len(members)):
            if r not in seen and members[s] & members[r]:
                seen.add(r)
                frontier.append(r)
    assert len(seen) == len(members)


params = st.tuples(st.integers(2, 400), st.integers(2, 60)).flatmap(
    lambda nt: st.tuples(st.just(nt[0]), st.just(nt[1]), st.integers(1, nt[1] - 1))
)


@settings(max_examples=150, deadline=None)
@given(params, st.sampled_from(["interleave", "sliding"]), st.integers(0, 3))
def test_invariants_interleave_sliding(p, strategy, seed):
    n, t, o = p
    path = np.random.default_rng(seed).permutation(n + 3)[:n]
    part = partition_sequence(path, PartitionOptions(strategy=strategy, subset_size=t, overlap=o))
    _check_invariants(part, path, t, o)


@settings(max_examples=40, deadline=None)
@given(params)
def test_invariants_refined_and_graph(p):
    n, t, o = p
    sim = _sim(n)
    path = np.arange(n)
    for opts in (
        PartitionOptions(strategy="interleave", refined=True, subset_size=t, overlap=o),
        PartitionOptions(strategy="graph", subset_size=t, overlap=o),
    ):
        part = partition_sequence(path, opts, similarity=sim)
        _check_invariants(part, path, t, o)


@settings(max_examples=150, deadline=None)
@given(params)
def test_interleave_samples_whole_sequence(p):
    n, t, o = p
    part = partition_sequence(np.arange(n), PartitionOptions(subset_size=t, overlap=o))
    k = len(part.subsets)
    if k == 1:
        return
    for sub in part.subsets:
        q = np.sort(sub.images)  # path = arange, so images are path positions
        assert q[0] <= k and q[-1] >= n - 1 - k
        assert np.diff(q).max() <= k + 1


def test_paper_formula_when_n_is_k_squared():
    k = 7
    seq = interleaved_sequence(k * k, k)
    expected = [(i % k) * k + i // k for i in range(k * k)]
    assert seq.tolist() == expected


def test_exact_small_cases():
    assert window_layout(10, 4, 1) == [(0, 4), (3, 4), (6, 4)]
    part = partition_sequence(np.arange(10), PartitionOptions(subset_size=4, overlap=1))
    # K = 3 strided sequences: [0,3,6,9] [1,4,7] [2,5,8]; windows (0,4), (3,4), (6,4)
    assert [s.images.tolist() for s in part.subsets] == [[0, 3, 6, 9], [1, 4, 7, 9], [2, 5, 7, 8]]
    two = partition_sequence(np.array([5, 3]), PartitionOptions())
    assert len(two.subsets) == 1 and two.subsets[0].images.tolist() == [5, 3]
    small = partition_sequence(np.arange(100), PartitionOptions(strategy="sliding"))
    assert len(small.subsets) == 1 and len(small.subsets[0]) == 100


def test_layout_sizes_balanced_and_bounded():
    layout = window_layout(1000, 100, 5)
    sizes = [b for _, b in layout]
    assert len(layout) == 11 and max(sizes) <= 100 and max(sizes) - min(sizes) <= 1
    assert sum(sizes) - 10 * 5 == 1000


@pytest.mark.parametrize(("t", "o"), [(1, 0), (10, 10), (10, 0), (5, 7)])
def test_invalid_parameters_raise_config_error(t, o):
    with pytest.raises(ConfigError):
        PartitionOptions(subset_size=t, overlap=o)


def test_strategies_needing_similarity_raise():
    with pytest.raises(ConfigError):
        partition_sequence(np.arange(50), PartitionOptions(strategy="graph", subset_size=10))
    with pytest.raises(ConfigError):
        partition_sequence(np.arange(50), PartitionOptions(refined=True, subset_size=10))
    auto = partition_sequence(np.arange(1500), PartitionOptions())
    assert auto.refined is False  # automatic refinement falls back without a similarity


def test_refined_automatic_above_threshold_and_deterministic():
    n = 1200
    sim = _sim(n, seed=3)
    a = partition_sequence(np.arange(n), PartitionOptions(), similarity=sim)
    b = partition_sequence(np.arange(n), PartitionOptions(), similarity=sim)
    assert a.refined and a.records() == b.records()
    off = partition_sequence(np.arange(n), PartitionOptions(refined=False), similarity=sim)
    assert not off.refined


def test_graph_clusters_are_similar_inside():
    x, rank = trajectory_descriptors(300, dim=32, seed=1)
    sim = DenseSimilarity(x @ x.T)
    path = np.argsort(rank)  # the true order
    g = partition_sequence(path, PartitionOptions(strategy="graph", subset_size=60, overlap=5), sim)
    i = partition_sequence(path, PartitionOptions(subset_size=60, overlap=5))

    def mean_inner(part):
        vals = []
        for s in part.subsets:
            im = s.images
            blk = sim.block(im, im)
            vals.append((blk.sum() - np.trace(blk)) / (im.size * (im.size - 1)))
        return float(np.mean(vals))

    # clustering groups similar images; interleaving spreads them over the whole sequence
    assert mean_inner(g) > mean_inner(i)
