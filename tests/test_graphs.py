"""The graph primitives of :mod:`merg3r_flow.graphs`: components and union-find, known answers
and tie cases."""

from __future__ import annotations

import numpy as np

from merg3r_flow.graphs import UnionFind, component_labels, smallest_member


def test_components_of_a_known_graph() -> None:
    # 0-3-5, 1-4, 2 alone, 6-7 given as 7-6, a self-loop and a repeated edge
    u = np.array([3, 5, 4, 7, 2, 4])
    v = np.array([0, 3, 1, 6, 2, 1])
    labels = component_labels(8, u, v)
    assert labels.dtype == np.int64
    # numbered by smallest node: {0,3,5} -> 0, {1,4} -> 1, {2} -> 2, {6,7} -> 3
    assert labels.tolist() == [0, 1, 2, 0, 1, 0, 3, 3]
    assert smallest_member(labels).tolist() == [0, 1, 2, 6]
    assert smallest_member(labels)[labels].tolist() == [0, 1, 2, 0, 1, 0, 6, 6]


def test_component_numbering_does_not_depend_on_the_edge_order() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(1, 30))
        e = rng.integers(0, n, size=(int(rng.integers(0, 40)), 2))
        labels = component_labels(n, e[:, 0], e[:, 1])
        perm = rng.permutation(len(e))
        np.testing.assert_array_equal(labels, component_labels(n, e[perm, 1], e[perm, 0]))
        # first occurrences are increasing: label c first appears before label c + 1
        _, first = np.unique(labels, return_index=True)
        assert np.all(np.diff(first) > 0) and labels[0] == 0
        # same label <=> connected (a plain union-find agrees)
        uf = UnionFind(n)
        for a, b in e.tolist():
            uf.union(a, b)
        roots = np.array([uf.find(i) for i in range(n)])
        assert np.array_equal(labels[:, None] == labels[None], roots[:, None] == roots[None])


def test_no_edges_and_no_nodes() -> None:
    empty = np.zeros(0, np.int64)
    assert component_labels(4, empty, empty).tolist() == [0, 1, 2, 3]
    assert component_labels(0, empty, empty).tolist() == []


def test_union_find_keeps_the_second_root_and_reports_merges() -> None:
    uf = UnionFind(6)
    assert uf.union(0, 1)  # 0's set joins 1's: root 1
    assert uf.find(0) == 1 and uf.find(1) == 1
    assert uf.union(2, 0)  # root of the union is find(0) = 1
    assert uf.find(2) == 1
    assert not uf.union(0, 2)  # already one set: nothing changes
    assert uf.find(0) == 1
    assert uf.union(1, 5) and [uf.find(i) for i in range(6)] == [5, 5, 5, 3, 4, 5]


def test_union_find_next_free_slot() -> None:
    """The "smallest unused position >= q" use: using p merges it into p + 1."""
    uf = UnionFind(6)  # positions 0..4 and the sentinel 5
    for p in (1, 2, 0, 4):
        uf.union(p, p + 1)
    assert [uf.find(q) for q in range(6)] == [3, 3, 3, 3, 5, 5]


def test_union_find_path_compression() -> None:
    uf = UnionFind(5)
    for a in range(4):
        uf.union(a, a + 1)  # a chain 0 -> 1 -> 2 -> 3 -> 4
    assert uf.find(0) == 4
    assert uf.parent == [4, 4, 4, 4, 4]


def test_index_dtype_and_integer_ids() -> None:
    from merg3r_flow.graphs import index_dtype, integer_ids

    assert index_dtype(0) is np.int32 and index_dtype(2**31 - 1) is np.int32
    assert index_dtype(2**31) is np.int64
    narrow = np.array([[1, 2], [3, 4]], np.int32)
    assert integer_ids(narrow).dtype == np.int32 and integer_ids(narrow).shape == (4,)
    assert integer_ids(np.array([1.0, 2.0])).dtype == np.int64
    assert integer_ids([5, 6]).tolist() == [5, 6]
