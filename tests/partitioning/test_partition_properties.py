"""Invariants of every partition strategy across many N, T, O, plus exact small cases; with
detached groups (``split_groups``), the same invariants per group's sequence."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.ordering.oracle import DenseSimilarity
from merg3r_flow.ordering.synthetic import trajectory_descriptors
from merg3r_flow.partitioning import (
    PartitionOptions,
    group_sequences,
    partition_sequence,
    window_layout,
)
from merg3r_flow.partitioning.interleave import interleaved_sequence


def _sim(n: int, seed: int = 0) -> DenseSimilarity:
    x, _ = trajectory_descriptors(n, dim=16, seed=seed)
    return DenseSimilarity(x @ x.T)


def _check_invariants(part, path: np.ndarray, t: int, o: int, balanced: bool = True) -> None:
    """``balanced``: all sizes differ by at most one (else: every subset holds more than O)."""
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
    assert max(sizes) - min(sizes) <= 1 if balanced else min(sizes) > o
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


@settings(max_examples=100, deadline=None)
@given(params, st.integers(2, 4), st.integers(0, 3))
def test_strided_sliding_keeps_the_invariants_and_steps_at_most_the_stride(p, stride, seed):
    """Sliding with a stride lays out windows over each strided pass of the path: one chain of
    subsets, consecutive ones sharing exactly O images, none of O images or fewer; within
    every subset consecutive path positions are at most ``stride`` apart (where two passes
    meet a subset holds both passes of one place)."""
    n, t, o = p
    path = np.random.default_rng(seed).permutation(n + 3)[:n]
    opts = PartitionOptions(strategy="sliding", subset_size=t, overlap=o, stride=stride)
    part = partition_sequence(path, opts)
    _check_invariants(part, path, t, o, balanced=False)
    rank = {int(v): i for i, v in enumerate(path.tolist())}
    for sub in part.subsets:
        q = np.sort([rank[int(v)] for v in sub.images.tolist()])
        assert q.size < 2 or np.diff(q).max() <= stride


def test_strided_sliding_spans_stride_times_the_stretch():
    """2,000 frames, T = 100, O = 5, stride 2: every subset is every second frame of about 190,
    also the one where the two passes meet (the last 5 frames of the first pass with 91 of the
    second, over the same stretch); stride 1 is the contiguous partition."""
    from merg3r_flow.partitioning.sliding import strided_passes

    assert [r.tolist() for r in strided_passes(np.arange(7), 2)] == [[0, 2, 4, 6], [5, 3, 1]]
    assert [r.tolist() for r in strided_passes(np.arange(7), 3)] == [[0, 3, 6], [4, 1], [2, 5]]
    assert [r.tolist() for r in strided_passes(np.arange(2), 3)] == [[0], [1]]
    plain = partition_sequence(np.arange(2000), PartitionOptions(strategy="sliding"))
    part = partition_sequence(np.arange(2000), PartitionOptions(strategy="sliding", stride=2))
    assert len(plain.subsets) == 21 and len(part.subsets) == 22  # 11 windows per pass
    spans = [int(s.images.max() - s.images.min()) for s in part.subsets]
    inside = [s for s in part.subsets if len(set((s.images % 2).tolist())) == 1]
    assert len(inside) == 21
    for sub in inside:
        assert np.all(np.diff(np.sort(sub.images)) == 2)
        assert int(sub.images.max() - sub.images.min()) == 2 * (len(sub) - 1)
    (turn,) = [s for s in part.subsets if len(set((s.images % 2).tolist())) == 2]
    assert sorted(turn.images.tolist())[:3] == [1819, 1821, 1823]
    assert sorted(turn.images[turn.images % 2 == 0].tolist()) == [1990, 1992, 1994, 1996, 1998]
    assert max(int(s.images.max() - s.images.min()) for s in plain.subsets) == 99
    assert min(spans) >= 180
    with pytest.raises(ConfigError, match="stride"):
        PartitionOptions(strategy="interleave", stride=2)
    with pytest.raises(ValueError, match="stride must be >= 1"):
        strided_passes(np.arange(7), 0)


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


# --------------------------------------------------------------------------- groups


def _check_grouped(part, path: np.ndarray, groups: np.ndarray, opts: PartitionOptions) -> None:
    """Every sequence of :func:`group_sequences` is partitioned as a whole path would be: its
    subsets form one block of consecutive ids with its group, and satisfy the invariants on the
    sub-path; subsets of different groups share no image; small groups stay with group 0."""
    t, o = opts.subset_size, opts.overlap
    least = opts.min_group_images or t // 2
    sequences = group_sequences(path, groups, opts)
    assert sequences[0][0] == 0 or not np.isin(groups, [0]).any()
    assert sorted(np.concatenate([seq for _, seq in sequences]).tolist()) == sorted(path.tolist())
    labels = list(part.groups)
    assert labels == sorted(labels)  # group 0's subsets first, then the split groups by label
    assert len(labels) == len(part.subsets)
    group_of = dict(zip(path.tolist(), groups.tolist(), strict=True))
    start = 0
    for g, seq in sequences:
        count = labels.count(g)
        assert labels[start : start + count] == [g] * count
        block = part.subsets[start : start + count]
        _check_invariants(SimpleNamespace(subsets=block), seq, t, o)
        rank = {v: i for i, v in enumerate(path.tolist())}
        for sub in block:
            images = sub.images.tolist()
            assert images == sorted(images, key=rank.__getitem__)  # path order
            for v in images:
                if g == 0:
                    assert group_of[v] == 0 or np.count_nonzero(groups == group_of[v]) < least
                else:
                    assert group_of[v] == g
        start += count
    assert start == len(part.subsets)
    for a, b in itertools.combinations(range(len(part.subsets)), 2):
        if labels[a] != labels[b]:
            assert not set(part.subsets[a].images.tolist()) & set(part.subsets[b].images.tolist())


grouped = st.tuples(
    params,
    st.integers(1, 4),  # number of labels
    st.one_of(st.none(), st.integers(1, 80)),  # min_group_images
    st.integers(0, 3),  # seed
)


def _grouped_case(n: int, labels: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A shuffled path and random (non-contiguous) group labels, skewed towards group 0."""
    rng = np.random.default_rng(seed)
    path = rng.permutation(n)
    p = np.array([3.0] + [1.0] * (labels - 1))
    return path, rng.choice(labels, size=n, p=p / p.sum())


@settings(max_examples=150, deadline=None)
@given(grouped, st.sampled_from(["interleave", "sliding"]))
def test_invariants_per_group_interleave_sliding(case, strategy):
    (n, t, o), labels, least, seed = case
    path, groups = _grouped_case(n, labels, seed)
    opts = PartitionOptions(
        split_groups=True, strategy=strategy, subset_size=t, overlap=o, min_group_images=least
    )
    part = partition_sequence(path, opts, groups=groups)
    _check_grouped(part, path, groups, opts)


@settings(max_examples=40, deadline=None)
@given(grouped)
def test_invariants_per_group_refined_and_graph(case):
    (n, t, o), labels, least, seed = case
    path, groups = _grouped_case(n, labels, seed)
    sim = _sim(n)
    for opts in (
        PartitionOptions(
            split_groups=True, refined=True, subset_size=t, overlap=o, min_group_images=least
        ),
        PartitionOptions(
            split_groups=True, strategy="graph", subset_size=t, overlap=o, min_group_images=least
        ),
    ):
        part = partition_sequence(path, opts, similarity=sim, groups=groups)
        _check_grouped(part, path, groups, opts)


def test_groups_split_off_by_size_even_when_n_is_at_most_t():
    """Two places of 24 and 20 images: with T = 100 and the default min_group_images (50) they
    stay in one subset; with min_group_images = 20 each is a subset; split_groups off (or no
    groups) ignores them; with T = 20 each place is partitioned on its own. (``split_groups`` is
    off by default.)"""
    path = np.arange(44)
    groups = np.array([0] * 24 + [1] * 20)
    one = partition_sequence(path, PartitionOptions(split_groups=True), groups=groups)
    assert [s.images.tolist() for s in one.subsets] == [list(range(44))] and one.groups == (0,)
    two = partition_sequence(
        path, PartitionOptions(split_groups=True, min_group_images=20), groups=groups
    )
    assert [s.images.tolist() for s in two.subsets] == [list(range(24)), list(range(24, 44))]
    assert two.groups == (0, 1) and not any(s.is_overlap.any() for s in two.subsets)
    assert [r["group"] for r in two.records()] == [0] * 24 + [1] * 20
    off = PartitionOptions(min_group_images=20, split_groups=False)
    assert PartitionOptions().split_groups is False
    assert partition_sequence(path, off, groups=groups).groups == (0,)
    assert partition_sequence(
        path, PartitionOptions(split_groups=True, min_group_images=20)
    ).groups == (0,)
    split = partition_sequence(
        path, PartitionOptions(split_groups=True, subset_size=20), groups=groups
    )
    assert split.groups == (0, 0, 1)  # 24 images in two subsets (T = 20, O = 5), then 20
    assert set().union(*(s.images.tolist() for s in split.subsets[:2])) == set(range(24))
    assert split.subsets[2].images.tolist() == list(range(24, 44))


def test_small_groups_stay_with_group_zero_in_path_order():
    """A group below min_group_images is partitioned with group 0, interleaved in path order
    with it; a large group scattered along the path is gathered in path order."""
    path = np.array([9, 3, 7, 1, 8, 0, 6, 2, 5, 4])
    groups = np.array([0, 2, 1, 0, 1, 2, 1, 0, 1, 1])  # group 1: 5 images, group 2: 2
    opts = PartitionOptions(split_groups=True, subset_size=4, overlap=1, min_group_images=3)
    part = partition_sequence(path, opts, groups=groups)
    assert part.groups[-1] == 1 and set(part.groups) == {0, 1}
    zero = [s.images.tolist() for s, g in zip(part.subsets, part.groups, strict=True) if g == 0]
    assert sorted(set().union(*zero)) == [0, 1, 2, 3, 9]
    ones = [s.images.tolist() for s, g in zip(part.subsets, part.groups, strict=True) if g == 1]
    assert sorted(set().union(*ones)) == [4, 5, 6, 7, 8]
    seq = dict(group_sequences(path, groups, opts))
    assert seq[0].tolist() == [9, 3, 1, 0, 2] and seq[1].tolist() == [7, 8, 6, 5, 4]


def test_groups_must_align_with_the_path():
    with pytest.raises(InputError, match="aligned with the path"):
        partition_sequence(
            np.arange(5), PartitionOptions(split_groups=True), groups=np.zeros(4, np.int64)
        )
    with pytest.raises(InputError, match="aligned with the path"):
        partition_sequence(np.arange(5), PartitionOptions(split_groups=True), groups=np.zeros(5))
