"""Properties of the per-subset k-NN pair rule and the pseudo-video pairs."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.errors import InputError
from merg3r_flow.matching.pairs import PairList, pseudo_video_pairs, subset_knn_pairs, union_pairs
from merg3r_flow.ordering.similarity import TopKGraph


def _descriptors(n: int, seed: int = 0) -> np.ndarray:
    """Images along a noisy 1-D path: neighbours in index are neighbours in similarity."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 6 * np.pi, n)
    d = np.stack([np.cos(t), np.sin(t), np.cos(t / 3), np.sin(t / 3)], 1)
    return d + 0.01 * rng.normal(size=d.shape)


def _subsets(n: int, size: int = 20, overlap: int = 3) -> list[np.ndarray]:
    step = size - overlap
    return [np.arange(s, min(s + size, n)) for s in range(0, max(n - overlap, 1), step)]


def _cosine(d: np.ndarray) -> np.ndarray:
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return d @ d.T


def test_no_duplicates_and_canonical_order() -> None:
    d = _descriptors(100)
    res = subset_knn_pairs(_subsets(100), descriptors=d, k=5)
    assert np.all(res.pairs[:, 0] < res.pairs[:, 1])
    assert len(np.unique(res.pairs, axis=0)) == len(res)
    assert res.subset.shape == (len(res),)


def test_each_frame_starts_k_pairs_and_takes_next_neighbour() -> None:
    """Replay the rule: every frame's new partners are its nearest not-yet-matched frames."""
    n, k = 30, 4
    d = _descriptors(n, seed=3)
    sim = _cosine(d)
    subset = np.random.default_rng(1).permutation(n)  # one subset, frames in random order
    res = subset_knn_pairs([subset], descriptors=d, k=k)
    done: set[tuple[int, int]] = set()
    pos = 0
    for i in subset:
        order = [j for j in np.argsort(-sim[i], kind="stable") if j != i]
        expected = []
        for j in order:
            key = (min(i, j), max(i, j))
            if key not in done:
                expected.append(key)
            if len(expected) == k:
                break
        got = [tuple(p) for p in res.pairs[pos : pos + len(expected)].tolist()]
        assert got == expected
        done.update(expected)
        pos += len(expected)
        assert len(expected) == min(k, n - 1)  # enough unmatched partners: exactly k
    assert pos == len(res)


def test_small_subset_gives_all_pairs() -> None:
    """With fewer than k + 1 frames every pair is matched once (at most k partners each)."""
    d = _descriptors(4)
    res = subset_knn_pairs([np.arange(4)], descriptors=d, k=5)
    assert len(res) == 6
    degree = np.bincount(res.pairs.ravel(), minlength=4)
    assert degree.max() <= 3


def test_overlapping_subsets_do_not_rematch() -> None:
    d = _descriptors(60)
    subsets = _subsets(60, size=20, overlap=5)
    res = subset_knn_pairs(subsets, descriptors=d, k=5)
    assert len(np.unique(res.pairs, axis=0)) == len(res)
    for p, s in zip(res.pairs, res.subset, strict=True):  # each pair lies inside its subset
        assert set(p.tolist()) <= set(subsets[s].tolist())


def test_pairs_grow_linearly_with_n() -> None:
    counts = []
    for n in (100, 200, 400, 800):
        res = subset_knn_pairs(_subsets(n, 20, 3), descriptors=_descriptors(n), k=5)
        counts.append(len(res) / n)
    assert max(counts) / min(counts) < 1.1
    assert all(c <= 5 * 20 / 17 + 1e-9 for c in counts)  # at most k per frame and subset


def test_graph_input_matches_descriptor_input() -> None:
    """A top-k graph containing every subset neighbour gives the same pairs."""
    n = 40
    d = _descriptors(n, seed=5)
    sim = _cosine(d)
    np.fill_diagonal(sim, -np.inf)
    idx = np.argsort(-sim, axis=1, kind="stable")[:, : n - 1]
    graph = TopKGraph(idx, np.take_along_axis(sim, idx, 1).astype(np.float32))
    subsets = _subsets(n, 15, 3)
    a = subset_knn_pairs(subsets, graph=graph, k=3)
    b = subset_knn_pairs(subsets, descriptors=d, k=3)
    np.testing.assert_array_equal(a.pairs, b.pairs)


def test_truncated_graph_restricts_to_subset() -> None:
    n = 30
    d = _descriptors(n, seed=2)
    sim = _cosine(d)
    np.fill_diagonal(sim, -np.inf)
    idx = np.argsort(-sim, axis=1, kind="stable")[:, :6]
    graph = TopKGraph(idx, np.take_along_axis(sim, idx, 1).astype(np.float32))
    subset = np.arange(0, 30, 2)
    res = subset_knn_pairs([subset], graph=graph, k=5)
    assert set(res.pairs.ravel().tolist()) <= set(subset.tolist())
    for i, j in res.pairs:  # each pair was in the graph row of one of its frames
        assert j in idx[i] or i in idx[j]


def test_bad_inputs() -> None:
    with pytest.raises(InputError, match="outside"):
        subset_knn_pairs([np.array([0, 9])], descriptors=np.eye(3), k=2)
    with pytest.raises(InputError, match="k=0"):
        subset_knn_pairs([np.array([0, 1])], descriptors=np.eye(3), k=0)
    with pytest.raises(ValueError):
        subset_knn_pairs([np.array([0, 1])], k=2)


def test_pseudo_video_pairs() -> None:
    path = np.array([5, 3, 0, 1, 4, 2, 6, 7, 9, 8])
    res = pseudo_video_pairs(path, skips=(1, 2, 4, 8))
    expected = {
        tuple(sorted((int(path[t]), int(path[t + s]))))
        for s in (1, 2, 4, 8)
        for t in range(len(path) - s)
    }
    assert {tuple(p) for p in res.pairs.tolist()} == expected
    assert len(res) == len(expected) == 9 + 8 + 6 + 2
    assert np.all(res.subset == -1)
    assert len(pseudo_video_pairs(np.arange(1))) == 0
    with pytest.raises(InputError, match="skip"):
        pseudo_video_pairs(path, skips=(0,))


def test_union_pairs_keeps_the_first_list_and_adds_the_missing() -> None:
    first = PairList(np.array([[0, 3], [1, 2]]), np.array([4, 7]))
    second = PairList(np.array([[1, 2], [2, 3], [0, 1]]), np.array([-1, -1, -1]))
    both = union_pairs(first, second)
    assert both.pairs.tolist() == [[0, 3], [1, 2], [2, 3], [0, 1]]
    assert both.subset.tolist() == [4, 7, -1, -1]
    empty = PairList(np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    assert union_pairs(first, empty) is first and union_pairs(empty, second) is second
