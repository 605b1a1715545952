"""The ``partition`` engine: pseudo-video path -> overlapping subsets.

Strategies (see their modules for the exact constructions): ``"interleave"`` (paper; refined
interleaving automatically above ``refined_min_images``), ``"sliding"`` and ``"graph"``.
All share the window layout of :mod:`.layout` and the :class:`~.types.Partition` result.

Groups (``split_groups``): given the detached descriptor group of every path image (``order``'s
``group``), each group other than 0 with at least ``min_group_images`` images is partitioned on
its own: the path restricted to the group, in path order (a group need not be contiguous along
the path), with the same strategy, T and O (automatic refinement is decided per sequence, on
its length). Group 0's sequence holds group 0 and every group too small to be split off (a
weakly similar part of one scene is still reconstructed with it). The
sequences are partitioned in turn (group 0, then the split groups by label), their subsets
numbered consecutively; subsets of different sequences share no image, so each sequence's
invariants are those of a whole partition, and a group is split off even when N <= T. Two
unrelated places then never share a subset: each subset reconstructs one place instead of
whichever of the two is larger, and ``align`` keeps the largest connected component.

Caveat: descriptors cannot tell an unrelated place from a part of one scene that merely looks
different, and subsets of different groups share no frame, so ``align`` cannot join them even
when they are one scene: on fox (one object) splitting its groups apart aligned far fewer of
its frames than ``split_groups=False`` (see BENCHMARKS.md, Divide and conquer). The default
``min_group_images`` (T // 2 = 50 at the default T = 100) splits nothing there.
``split_groups`` is therefore off by default: turn it on (``--set partition.split_groups=true``)
for a folder known to hold several unrelated places.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.ordering.oracle import Similarity, as_similarity
from merg3r_flow.ordering.similarity import TopKGraph
from merg3r_flow.partitioning.graph import graph_members
from merg3r_flow.partitioning.interleave import interleave_members
from merg3r_flow.partitioning.layout import window_layout
from merg3r_flow.partitioning.refined import refined_members
from merg3r_flow.partitioning.sliding import sliding_members
from merg3r_flow.partitioning.types import Partition, make_partition

Strategy = Literal["interleave", "sliding", "graph"]


class PartitionOptions(BaseModel):
    """Options of :func:`partition_sequence`."""

    model_config = ConfigDict(extra="forbid")

    strategy: Strategy = "interleave"
    subset_size: int = Field(100, description="T, the most images per subset (>= 2)")
    overlap: int = Field(5, description="O, images shared by consecutive subsets (1 <= O < T)")
    anchors: int = Field(
        0,
        ge=0,
        description="A, images added to every interleaved subset of a sequence (frames evenly "
        "spaced along the pseudo-video; T counts them), so that every two subsets share them "
        "and align's subset graph has cycles instead of a chain; used where the sequence "
        "needs at least anchor_min_subsets subsets (interleave only: a contiguous subset "
        "could not register a far-away anchor)",
    )
    anchor_min_subsets: int = Field(
        8,
        ge=3,
        description="fewest subsets (without anchors) of a sequence that gets anchors: short "
        "chains hardly drift, and there an edge of a few anchors, some of them wrong in one "
        "subset, can only add error",
    )
    refined: bool | None = Field(
        None, description="refined interleaving; None = when N > refined_min_images"
    )
    refined_min_images: int = Field(1000, ge=1)
    refined_lookahead: int | None = Field(None, ge=1, description="None = 2 x subsets")
    stride: int = Field(
        1,
        ge=1,
        description="sliding only: each subset takes every stride-th frame of a stretch about "
        "stride x T frames long (the pseudo-video walked in stride passes, each laid out in "
        "windows), a longer baseline for a classical backend where frames are dense "
        "(BENCHMARKS.md, N = 2,000); the partition stage chooses it from the frame density "
        "(merg3r_flow.partitioning.density)",
    )
    graph_k: int = Field(10, ge=1, description="neighbours of the clustering graph")
    split_groups: bool = Field(
        False,
        description="partition every large detached descriptor group (order's 'group') on its "
        "own, so that no subset mixes two unrelated places",
    )
    min_group_images: int | None = Field(
        None,
        ge=1,
        description="smallest group split off; smaller groups stay with group 0 "
        "(None = subset_size // 2)",
    )
    seed: int = 0

    @model_validator(mode="after")
    def _check(self) -> PartitionOptions:
        if self.subset_size < 2:
            raise ConfigError(f"subset_size must be >= 2, got {self.subset_size}")
        if not 1 <= self.overlap < self.subset_size:
            raise ConfigError(
                f"overlap must satisfy 1 <= overlap < subset_size ({self.subset_size}), "
                f"got {self.overlap}"
            )
        if self.anchors and self.strategy != "interleave":
            raise ConfigError(
                f"anchors ({self.anchors}) are for interleaved subsets only; set "
                f"partition.anchors=0 with strategy {self.strategy!r}"
            )
        stride = self.stride  # a subclass may also take "auto", resolved to 1 off sliding
        if isinstance(stride, int) and stride > 1 and self.strategy not in ("sliding", "auto"):
            raise ConfigError(
                f"stride ({self.stride}) is for sliding subsets only; set partition.stride=1 "
                f"with strategy {self.strategy!r}"
            )
        if self.anchors and self.overlap + self.anchors >= self.subset_size:
            raise ConfigError(
                f"anchors + overlap ({self.anchors} + {self.overlap}) must be below "
                f"subset_size ({self.subset_size}); lower partition.anchors"
            )
        return self


def _to_similarity(
    similarity: np.ndarray
    | TopKGraph
    | Similarity
    | Callable[[np.ndarray, np.ndarray], np.ndarray]
    | None,
) -> Similarity | None:
    if similarity is None or isinstance(similarity, Similarity | TopKGraph | np.ndarray):
        return None if similarity is None else as_similarity(similarity)
    raise InputError("similarity must be a dense [N, N] matrix, a TopKGraph or a Similarity object")


def group_sequences(
    path: np.ndarray, groups: np.ndarray | None, options: PartitionOptions
) -> list[tuple[int, np.ndarray]]:
    """The sequences partitioned separately, as ``(group, sub-path)`` in partition order.

    Args:
        path: [N] int64 image indices in pseudo-video order.
        groups: [N] int group of each path image (aligned with ``path``), or None; negative
            labels count as group 0.
        options: ``split_groups`` and ``min_group_images`` decide what is split off.

    Returns:
        group 0's sequence (group 0 and every group too small to be split off, in path order;
        left out when empty), then each split group's sub-path, by ascending group label.
    """
    if groups is None or not options.split_groups:
        return [(0, path)]
    labels, counts = np.unique(groups, return_counts=True)
    least = options.min_group_images or options.subset_size // 2
    split = [int(g) for g, c in zip(labels, counts, strict=True) if g > 0 and c >= least]
    rest = ~np.isin(groups, split)
    out = [(0, path[rest])] if rest.any() else []
    return out + [(g, path[groups == g]) for g in split]


def anchor_positions(n: int, anchors: int) -> np.ndarray:
    """[A'] int64 path positions of ``anchors`` frames evenly spaced along a path of ``n``
    images (the middles of ``anchors`` equal stretches; fewer when ``n`` is smaller)."""
    return np.unique(np.minimum(((np.arange(anchors) + 0.5) * n / anchors).astype(np.int64), n - 1))


def _members(
    path: np.ndarray, opts: PartitionOptions, sim: Similarity | None
) -> tuple[list[np.ndarray], bool]:
    """Member images of the subsets of one sequence, and whether it was refined.

    With ``anchors``, where the sequence needs at least ``anchor_min_subsets`` subsets of
    ``T`` images: the anchor frames leave the path, the rest is partitioned with subsets of
    ``T - A``, and the anchors join every subset."""
    layout = window_layout(path.size, opts.subset_size, opts.overlap)
    if opts.anchors and len(layout) >= opts.anchor_min_subsets:
        at = anchor_positions(path.size, opts.anchors)
        rest = np.delete(path, at)
        smaller = opts.model_copy(update={"subset_size": opts.subset_size - at.size, "anchors": 0})
        members, refined = _members(rest, smaller, sim)
        return [np.concatenate([m, path[at]]) for m in members], refined
    t, o = opts.subset_size, opts.overlap
    if opts.strategy == "interleave":
        refined = opts.refined if opts.refined is not None else path.size > opts.refined_min_images
        if refined and sim is None:
            if opts.refined:
                raise ConfigError(
                    "refined interleaving needs a similarity; pass one or set refined=False"
                )
            refined = False
        if refined:
            return refined_members(path, sim, t, o, opts.refined_lookahead), True
        return interleave_members(path, t, o), False
    if opts.strategy == "sliding":
        return sliding_members(path, t, o, opts.stride), False
    if sim is None:
        raise ConfigError("strategy 'graph' needs a similarity matrix or top-k graph")
    return graph_members(path, sim, t, o, opts.graph_k), False


def partition_sequence(
    path: np.ndarray,
    options: PartitionOptions | None = None,
    similarity: np.ndarray | TopKGraph | Similarity | None = None,
    groups: np.ndarray | None = None,
) -> Partition:
    """Split the pseudo-video ``path`` into overlapping subsets.

    Args:
        path: [N] int64 image indices in pseudo-video order (distinct).
        options: partition options.
        similarity: over the image indices of ``path`` (dense [N_all, N_all] matrix, top-k
            graph, or Similarity); needed by ``"graph"`` and refined interleaving.
        groups: optional [N] int detached group of each path image (aligned with ``path``;
            ``order``'s ``group``); large groups are partitioned on their own (module
            docstring). None: one sequence.

    Raises:
        ConfigError: a strategy needs a similarity that was not given.
        InputError: empty path, repeated images, or ``groups`` not aligned with ``path``.
    """
    opts = options or PartitionOptions()
    path = np.asarray(path, np.int64)
    if path.ndim != 1 or path.size == 0:
        raise InputError("path must be a non-empty 1-D array of image indices")
    if np.unique(path).size != path.size:
        raise InputError("path repeats an image index; each image must appear once")
    if groups is not None:
        groups = np.asarray(groups)
        if groups.shape != path.shape or not np.issubdtype(groups.dtype, np.integer):
            raise InputError(
                f"groups must be [N] integers aligned with the path ({path.size} images), got "
                f"shape {groups.shape} of {groups.dtype}"
            )
    sim = _to_similarity(similarity)
    if sim is not None and path.max() >= sim.n:
        raise InputError(f"path holds image {path.max()} but the similarity has {sim.n} images")
    members: list[np.ndarray] = []
    subset_groups: list[int] = []
    refined = False
    for g, seq in group_sequences(path, groups, opts):
        m, r = _members(seq, opts, sim)
        members += m
        subset_groups += [g] * len(m)
        refined = refined or r
    t, o = opts.subset_size, opts.overlap
    return make_partition(members, path, opts.strategy, refined, t, o, subset_groups)
