"""Anchor frames of interleaved subsets (``partition.anchors``): shared by every subset of a
sequence so that align's subset graph is complete instead of a chain."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from merg3r_flow.errors import ConfigError
from merg3r_flow.partitioning.partition import (
    PartitionOptions,
    anchor_positions,
    partition_sequence,
)


def test_anchor_positions_are_the_middles_of_equal_stretches() -> None:
    assert anchor_positions(100, 4).tolist() == [12, 37, 62, 87]
    assert anchor_positions(3, 4).tolist() == [0, 1, 2]


@pytest.mark.parametrize(
    ("n", "t", "o", "a", "least"), [(500, 40, 5, 4, 8), (1000, 100, 5, 4, 8), (97, 20, 3, 2, 3)]
)
def test_every_two_subsets_share_the_anchors(n: int, t: int, o: int, a: int, least: int) -> None:
    rng = np.random.default_rng(n)
    path = rng.permutation(n)
    opts = PartitionOptions(subset_size=t, overlap=o, anchors=a, anchor_min_subsets=least)
    part = partition_sequence(path, opts)
    plain = partition_sequence(path, PartitionOptions(subset_size=t, overlap=o))
    anchors = set(path[anchor_positions(n, a)].tolist())
    sets = [set(s.images.tolist()) for s in part.subsets]
    assert len(sets) > 2 and all(len(s) <= t for s in sets)
    assert set().union(*sets) == set(path.tolist())
    for x, y in itertools.combinations(range(len(sets)), 2):
        assert anchors <= sets[x] & sets[y]
        if y == x + 1:
            assert len(sets[x] & sets[y]) >= o + a
    for sub in part.subsets:  # ordered by path position, anchors flagged as shared
        rank = {int(v): i for i, v in enumerate(path.tolist())}
        assert [rank[i] for i in sub.images.tolist()] == sorted(rank[i] for i in sub.images)
        assert all(f for i, f in zip(sub.images, sub.is_overlap, strict=True) if i in anchors)
    # about one subset more than without anchors, never fewer
    assert len(plain.subsets) <= len(part.subsets) <= len(plain.subsets) + 2


@pytest.mark.parametrize(("n", "least"), [(150, 3), (500, 8)])
def test_no_anchors_below_anchor_min_subsets(n: int, least: int) -> None:
    path = np.arange(n)
    t = 80  # 2 and 7 subsets
    opts = PartitionOptions(subset_size=t, overlap=5, anchors=4, anchor_min_subsets=least)
    with_a = partition_sequence(path, opts)
    without = partition_sequence(path, PartitionOptions(subset_size=t, overlap=5))
    assert len(without.subsets) < least
    assert [s.images.tolist() for s in with_a.subsets] == [
        s.images.tolist() for s in without.subsets
    ]


def test_anchors_are_refused_with_contiguous_subsets_and_when_they_fill_a_subset() -> None:
    with pytest.raises(ConfigError, match="interleaved subsets only"):
        PartitionOptions(strategy="sliding", anchors=2)
    with pytest.raises(ConfigError, match=r"lower partition\.anchors"):
        PartitionOptions(subset_size=10, overlap=5, anchors=5)


@pytest.mark.parametrize(
    ("strategy", "t", "o", "given", "expected"),
    [("interleave", 100, 5, None, 4), ("interleave", 6, 2, None, 1), ("interleave", 8, 5, None, 0),
     ("sliding", 100, 5, None, 0), ("interleave", 100, 5, 7, 7)],
)  # fmt: skip
def test_the_stage_resolves_its_default_anchors_by_strategy_and_size(
    strategy: str, t: int, o: int, given: int | None, expected: int
) -> None:
    from merg3r_flow.stages.partition import PartitionParams, resolved_anchors

    params = PartitionParams(strategy=strategy, subset_size=t, overlap=o, anchors=given)
    assert resolved_anchors(params) == expected
    # whatever the default resolves to is valid for the engine (stride: resolved from data)
    PartitionOptions.model_validate({**params.model_dump(), "anchors": expected, "stride": 1})
