"""Ordering: similarity, outliers and the pseudo-video path (the algorithms behind ``order``)."""

from merg3r_flow.ordering.bounds import PathBounds, path_upper_bound
from merg3r_flow.ordering.oracle import (
    DenseSimilarity,
    DescriptorSimilarity,
    GraphSimilarity,
    Similarity,
    as_similarity,
)
from merg3r_flow.ordering.order import (
    OrderOptions,
    OrderResult,
    order_from_similarity,
    order_images,
)
from merg3r_flow.ordering.outliers import OutlierOptions, OutlierReport, detect_outliers
from merg3r_flow.ordering.path import PathSolution, path_weight, solve_path
from merg3r_flow.ordering.similarity import TopKGraph, similarity_matrix, topk_graph

__all__ = [
    "DenseSimilarity",
    "DescriptorSimilarity",
    "GraphSimilarity",
    "OrderOptions",
    "OrderResult",
    "OutlierOptions",
    "OutlierReport",
    "PathBounds",
    "PathSolution",
    "Similarity",
    "TopKGraph",
    "as_similarity",
    "detect_outliers",
    "order_from_similarity",
    "order_images",
    "path_upper_bound",
    "path_weight",
    "similarity_matrix",
    "solve_path",
    "topk_graph",
]
