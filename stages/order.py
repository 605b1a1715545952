"""Stage ``order``: the pseudo-video, a max-similarity Hamiltonian path over the images.

Reads: ``embed/descriptors.zarr``.
Writes: the artifacts of ``SPEC.outputs`` (the order and the similarity graph).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.ordering.order import OrderOptions
from merg3r_flow.ordering.similarity import TopKGraph
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.schemas.artifacts import OrderRow, SimilarityGroup

ORDER = ArtifactSpec(
    "order", "order.parquet", "table", OrderRow,
    help="the path, then the outliers; each kept image with its detached descriptor group",
)  # fmt: skip
SIMILARITY = ArtifactSpec(
    "similarity", "similarity.zarr", "zarr", SimilarityGroup,
    help="top-k graph, dense M when small, the path weight against its provable upper bound",
)  # fmt: skip


class OrderParams(OrderOptions):
    """Parameters of ``merg3r order`` (the ordering options, plus what is stored)."""

    store_dense_max_n: int = Field(
        4096, ge=0, description="store the dense similarity matrix up to this many images"
    )
    similarity: Literal["descriptor", "mnn"] = Field(
        "descriptor",
        description="'descriptor': cosine of global descriptors; 'mnn': the official code's "
        "blend with a mutual-nearest-neighbour patch score on top candidates (dinov2 only)",
    )
    mnn_alpha: float = Field(0.7, ge=0, le=1, description="weight of the cosine in 'mnn'")
    mnn_candidates: int = Field(30, ge=2, description="candidate partners per image for 'mnn'")


def mnn_graph(
    ctx: StageContext[OrderParams], descriptors: np.ndarray, image_ids: np.ndarray
) -> TopKGraph:
    """Top candidates by cosine, rescored with the backend's mutual-NN patch score.

    Rows are re-sorted by the blended score; pairs outside the candidates count as unrelated.
    """
    from merg3r_flow.catalog import check_relpath
    from merg3r_flow.descriptors.base import PairRescorer
    from merg3r_flow.descriptors.registry import create_backend
    from merg3r_flow.descriptors.rescore import rescore_candidates
    from merg3r_flow.errors import ConfigError, option_hint
    from merg3r_flow.ordering.similarity import topk_graph
    from merg3r_flow.progress import progress_bar
    from merg3r_flow.schemas.artifacts import CatalogRow, DescriptorsGroup
    from merg3r_flow.store import open_zarr, read_table

    params = ctx.params
    _group, attrs = open_zarr(ctx.input_path("embed", "descriptors"), DescriptorsGroup)
    backend = create_backend(attrs.backend, attrs.backend_options)
    if not isinstance(backend, PairRescorer):
        raise ConfigError(
            f"order.similarity=mnn needs patch tokens, which the '{attrs.backend}' descriptor "
            f"backend does not have; embed with {option_hint('embed', 'descriptor', 'dinov2')} or "
            f"pass {option_hint('order', 'similarity', 'descriptor')}"
        )
    catalog = read_table(ctx.input_path("embed", "catalog"), CatalogRow)
    relpath = dict(
        zip(
            catalog.column("image_id").to_pylist(),
            catalog.column("relpath").to_pylist(),
            strict=True,
        )
    )
    paths = [Path(attrs.image_root) / check_relpath(relpath[int(i)]) for i in image_ids]
    k = min(params.mnn_candidates, len(image_ids) - 1)
    graph = topk_graph(descriptors, k, params.block_size)
    with progress_bar("mnn rescoring", len(paths)) as update:
        scores = rescore_candidates(
            paths, graph.indices, graph.scores, backend, alpha=params.mnn_alpha, progress=update
        )
    scores = np.where(np.isfinite(scores), scores, -1.0).astype(np.float32)
    order = np.argsort(-scores, axis=1, kind="stable")
    rows = np.arange(len(paths))[:, None]
    return TopKGraph(graph.indices[rows, order], scores[rows, order])


def run(ctx: StageContext[OrderParams]) -> StageResult:
    from merg3r_flow.ordering.order import order_from_similarity, order_images
    from merg3r_flow.ordering.similarity import similarity_matrix, topk_graph
    from merg3r_flow.schemas.artifacts import DescriptorsGroup
    from merg3r_flow.store import open_zarr, write_table, write_zarr

    params = ctx.params
    group, _attrs = open_zarr(ctx.input_path("embed", "descriptors"), DescriptorsGroup)
    image_ids = np.asarray(group["image_ids"][:], np.int64)
    descriptors = np.asarray(group["descriptors"][:], np.float32)
    own = {"store_dense_max_n", "similarity", "mnn_alpha", "mnn_candidates"}
    options = OrderOptions.model_validate(params.model_dump(exclude=own))
    n = len(image_ids)
    graph = None
    if params.similarity == "mnn" and n > 2:
        graph = mnn_graph(ctx, descriptors, image_ids)
        result = order_from_similarity(graph, options)
    else:
        result = order_images(descriptors, options)

    path, outliers = result.path, result.outliers
    sim_next = [None if not np.isfinite(v) else float(v) for v in result.similarity_to_next]
    write_table(
        ORDER.at(ctx.out_dir),
        OrderRow,
        {
            "rank": list(range(len(path))) + [None] * len(outliers),
            "image_id": image_ids[np.concatenate([path, outliers]).astype(np.int64)],
            "similarity_to_next": sim_next + [None] * len(outliers),
            "is_outlier": [False] * len(path) + [True] * len(outliers),
            "outlier_reason": [None] * len(path) + list(result.outlier_reasons),
            "group": [int(g) for g in result.groups[path]] + [None] * len(outliers),
        },
    )
    k = min(params.k, max(n - 1, 1))
    arrays: dict[str, np.ndarray] = {"image_ids": image_ids}
    if graph is not None:
        arrays["neighbors"], arrays["neighbor_similarity"] = graph.indices, graph.scores
    elif n > 1:
        graph = topk_graph(descriptors, k, params.block_size)
        arrays["neighbors"], arrays["neighbor_similarity"] = graph.indices, graph.scores
    else:
        arrays["neighbors"] = np.zeros((n, 0), np.int64)
        arrays["neighbor_similarity"] = np.zeros((n, 0), np.float32)
    if n <= params.store_dense_max_n and params.similarity == "descriptor":
        arrays["similarity"] = similarity_matrix(descriptors, params.block_size).astype(np.float32)
    attrs = SimilarityGroup(
        representation=result.representation,
        path_weight=float(result.path_weight),
        upper_bound=float(result.upper_bound),
        gap=float(result.gap),
        construction_weight=float(result.construction_weight),
        moves=int(result.moves),
        exact=bool(result.exact),
        num_outliers=len(outliers),
    )
    chunks = {"similarity": (min(n, 1024), min(n, 1024))}
    write_zarr(SIMILARITY.at(ctx.out_dir), SimilarityGroup, attrs, arrays, chunks=chunks)
    return StageResult(
        outputs=[ORDER.path, SIMILARITY.path],
        summary={
            "images": n,
            "outliers": len(outliers),
            "groups": len(result.group_sizes),
            "group_sizes": result.group_sizes,
            "path_weight": round(float(result.path_weight), 4),
            "upper_bound": round(float(result.upper_bound), 4),
            "gap": round(float(result.gap), 4),
            "group_runs": result.group_runs,
        },
    )


SPEC = StageSpec(
    name="order",
    help="Order the images into a pseudo-video (max-similarity Hamiltonian path).",
    params=OrderParams,
    upstream=("embed",),
    run=run,
    outputs=(ORDER, SIMILARITY),
)
