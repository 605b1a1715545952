"""The ``order`` engine: descriptors (or a similarity) -> outliers removed -> pseudo-video path.

Representation: with descriptors, N <= ``dense_max_n`` forms the dense float32 matrix M
(4 N^2 bytes; 1.6 GB at N = 20,000); above it only the exact top-k graph is built block-wise and
pair similarities are dot products on demand (``"sparse"``). A given dense M is used as is
(``"dense"``); a given top-k graph alone is ``"graph"`` (unlisted pairs count as -1, so the
reported path weight is a lower bound of the true one).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.errors import InputError
from merg3r_flow.ordering.bounds import path_upper_bound
from merg3r_flow.ordering.oracle import (
    DenseSimilarity,
    DescriptorSimilarity,
    GraphSimilarity,
    Similarity,
    subset_similarity,
)
from merg3r_flow.ordering.outliers import OutlierOptions, detect_outliers
from merg3r_flow.ordering.path import consecutive_similarities, solve_path
from merg3r_flow.ordering.similarity import (
    TopKGraph,
    choose_representation,
    normalize_descriptors,
    similarity_matrix,
)

UsedRepresentation = Literal["dense", "sparse", "graph"]


class OrderOptions(BaseModel):
    """Options of :func:`order_images`."""

    model_config = ConfigDict(extra="forbid")

    dense_max_n: int = Field(5_000, ge=1, description="largest N that forms the dense M")
    k: int = Field(10, ge=2, description="neighbours per image (graph, local search, bound)")
    block_size: int = Field(1024, ge=1, description="rows per block in similarity passes")
    local_search: bool = Field(True, description="run 2-opt / Or-opt after construction")
    or_opt: bool = Field(True, description="include Or-opt moves in the local search")
    max_improvements: int = Field(1_000_000, ge=0, description="local-search move budget")
    time_limit_s: float | None = Field(
        None, gt=0, description="local-search time limit (makes the result timing-dependent)"
    )
    exact_max_n: int = Field(9, ge=0, le=14, description="solve exactly up to this N")
    bound_iterations: int = Field(50, ge=0, description="subgradient steps of the tree bound")
    outliers: bool = Field(True, description="detect and remove outliers")
    outlier: OutlierOptions = Field(default_factory=OutlierOptions)
    seed: int = Field(0, description="tie-breaking seed")


@dataclass(frozen=True)
class OrderResult:
    """The pseudo-video order of the kept images.

    Attributes:
        path: [N_kept] int64 image indices (into the input) in pseudo-video order.
        outliers: [N_out] int64 removed image indices (sorted).
        outlier_reasons: one-line reason per removed image, matching ``outliers``.
        groups: [N] int64 detached-group label of every input image (see
            :mod:`~merg3r_flow.ordering.outliers`): 0 for the largest group and every image
            linked to it, 1, 2, ... for the other detached groups (largest first), -1 for the
            removed images; all kept images are 0 when detection did not run. The path is not
            guaranteed to keep a group contiguous (a max-weight path usually does, since the
            links between groups are weak, but nothing forces it).
        similarity_to_next: [N_kept] float64 similarity of path[i] to path[i+1]; last is NaN.
        path_weight: sum of ``similarity_to_next`` (a lower bound for ``"graph"``).
        upper_bound: provable upper bound on the best path weight over the kept images.
        degree_bound / tree_bound: the two bounds whose minimum is ``upper_bound``.
        representation: ``"dense"``, ``"sparse"`` or ``"graph"``.
        construction_weight: path weight before local search.
        moves: improving local-search moves.
        exact: the path is a proven optimum.
        timings: seconds per step.
    """

    path: np.ndarray
    outliers: np.ndarray
    outlier_reasons: tuple[str, ...]
    groups: np.ndarray
    similarity_to_next: np.ndarray
    path_weight: float
    upper_bound: float
    degree_bound: float
    tree_bound: float
    representation: UsedRepresentation
    construction_weight: float
    moves: int
    exact: bool
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def gap(self) -> float:
        """Relative optimality gap 1 - weight / bound (0 when the bound is not positive)."""
        if self.upper_bound <= 0:
            return 0.0
        return float(max(0.0, 1.0 - self.path_weight / self.upper_bound))

    @property
    def group_sizes(self) -> list[int]:
        """Kept images per group, indexed by group label (group 0 first)."""
        kept = self.groups[self.groups >= 0]
        return np.bincount(kept).astype(int).tolist() if kept.size else []

    @property
    def group_runs(self) -> int:
        """Contiguous runs of one group along the path (the number of groups when every group is
        contiguous)."""
        g = self.groups[self.path]
        return int(g.size > 0) + int(np.count_nonzero(g[1:] != g[:-1]))


def _order(
    sim: Similarity,
    options: OrderOptions,
    representation: UsedRepresentation,
    zero_rows: np.ndarray | None,
    timings: dict[str, float],
) -> OrderResult:
    n = sim.n
    t0 = time.perf_counter()
    if options.outliers:
        report = detect_outliers(sim, options.outlier, zero_rows=zero_rows)
        out_idx, reasons = report.indices, report.reasons
        groups = report.groups
    else:
        if zero_rows is not None and zero_rows.any():
            out_idx = np.flatnonzero(zero_rows).astype(np.int64)
            reasons = tuple("zero descriptor" for _ in out_idx)
        else:
            out_idx, reasons = np.zeros(0, np.int64), ()
        groups = np.zeros(n, np.int64)
        groups[out_idx] = -1
    mask = np.ones(n, bool)
    mask[out_idx] = False
    kept = np.flatnonzero(mask).astype(np.int64)
    if kept.size == 0:
        raise InputError("every image was flagged as an outlier; disable outlier detection")
    sub = subset_similarity(sim, kept)
    timings["outliers"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sol = solve_path(
        sub,
        k=options.k,
        seed=options.seed,
        local_search_enabled=options.local_search,
        or_opt=options.or_opt,
        max_improvements=options.max_improvements,
        time_limit_s=options.time_limit_s,
        exact_max_n=options.exact_max_n,
    )
    timings["path"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if sol.exact:
        deg = tree = ub = sol.weight
    elif isinstance(sub, GraphSimilarity) and sub.graph.k < 2:
        deg = tree = ub = np.inf
    else:
        b = path_upper_bound(
            sub, k=options.k, iterations=options.bound_iterations, target=sol.weight
        )
        deg, tree, ub = b.degree, b.spanning_tree, b.best
    timings["bound"] = time.perf_counter() - t0
    return OrderResult(
        path=kept[sol.path],
        outliers=out_idx,
        outlier_reasons=tuple(reasons),
        groups=np.asarray(groups, np.int64),
        similarity_to_next=consecutive_similarities(sol.path, sub),
        path_weight=sol.weight,
        upper_bound=float(ub),
        degree_bound=float(deg),
        tree_bound=float(tree),
        representation=representation,
        construction_weight=sol.construction_weight,
        moves=sol.moves,
        exact=sol.exact,
        timings=timings,
    )


def order_images(descriptors: np.ndarray, options: OrderOptions | None = None) -> OrderResult:
    """Order images into a pseudo-video from their global descriptors.

    Args:
        descriptors: [N, D] global descriptors (L2-normalised float32 from ``embed``).
        options: ordering options.

    Raises:
        InputError: empty, non-2-D or non-finite descriptors.
    """
    opts = options or OrderOptions()
    x = normalize_descriptors(descriptors)
    n = x.shape[0]
    if n == 0:
        raise InputError("descriptors are empty: no images to order")
    zero_rows = ~(np.abs(x).sum(axis=1) > 0)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    rep = choose_representation(n, opts.dense_max_n)
    sim: Similarity
    if rep == "dense":
        sim = DenseSimilarity(similarity_matrix(x, opts.block_size), opts.block_size)
    else:
        sim = DescriptorSimilarity(x, opts.block_size)
        if n > 1:
            sim.neighbours(max(opts.k, opts.outlier.k))
    timings["similarity"] = time.perf_counter() - t0
    return _order(sim, opts, rep, zero_rows, timings)


def order_from_similarity(
    similarity: np.ndarray | TopKGraph, options: OrderOptions | None = None
) -> OrderResult:
    """Order images from a given dense [N, N] similarity matrix or exact top-k graph."""
    opts = options or OrderOptions()
    if isinstance(similarity, TopKGraph):
        sim: Similarity = GraphSimilarity(similarity)
        rep: UsedRepresentation = "graph"
    else:
        sim = DenseSimilarity(similarity, opts.block_size)
        rep = "dense"
    if sim.n == 0:
        raise InputError("similarity is empty: no images to order")
    return _order(sim, opts, rep, None, {})
