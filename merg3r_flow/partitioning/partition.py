"""The ``partition`` engine: pseudo-video path -> overlapping subsets.

Strategies (see their modules for the exact constructions): ``"interleave"`` (paper; refined
interleaving automatically above ``refined_min_images``), ``"sliding"`` and ``"graph"``.
All share the window layout of :mod:`.layout` and the :class:`~.types.Partition` result.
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
    refined: bool | None = Field(
        None, description="refined interleaving; None = when N > refined_min_images"
    )
    refined_min_images: int = Field(1000, ge=1)
    refined_lookahead: int | None = Field(None, ge=1, description="None = 2 x subsets")
    graph_k: int = Field(10, ge=1, description="neighbours of the clustering graph")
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


def partition_sequence(
    path: np.ndarray,
    options: PartitionOptions | None = None,
    similarity: np.ndarray | TopKGraph | Similarity | None = None,
) -> Partition:
    """Split the pseudo-video ``path`` into overlapping subsets.

    Args:
        path: [N] int64 image indices in pseudo-video order (distinct).
        options: partition options.
        similarity: over the image indices of ``path`` (dense [N_all, N_all] matrix, top-k
            graph, or Similarity); needed by ``"graph"`` and refined interleaving.

    Raises:
        ConfigError: a strategy needs a similarity that was not given.
        InputError: empty path or repeated images.
    """
    opts = options or PartitionOptions()
    path = np.asarray(path, np.int64)
    if path.ndim != 1 or path.size == 0:
        raise InputError("path must be a non-empty 1-D array of image indices")
    if np.unique(path).size != path.size:
        raise InputError("path repeats an image index; each image must appear once")
    sim = _to_similarity(similarity)
    if sim is not None and path.max() >= sim.n:
        raise InputError(f"path holds image {path.max()} but the similarity has {sim.n} images")
    t, o = opts.subset_size, opts.overlap
    refined = False
    if opts.strategy == "interleave":
        refined = opts.refined if opts.refined is not None else path.size > opts.refined_min_images
        if refined and sim is None:
            if opts.refined:
                raise ConfigError(
                    "refined interleaving needs a similarity; pass one or set refined=False"
                )
            refined = False
        if refined:
            members = refined_members(path, sim, t, o, opts.refined_lookahead)
        else:
            members = interleave_members(path, t, o)
    elif opts.strategy == "sliding":
        members = sliding_members(path, t, o)
    else:
        if sim is None:
            raise ConfigError("strategy 'graph' needs a similarity matrix or top-k graph")
        members = graph_members(path, sim, t, o, opts.graph_k)
    return make_partition(members, path, opts.strategy, refined, t, o)
