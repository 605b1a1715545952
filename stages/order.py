"""Stage ``order``: the pseudo-video, a max-similarity Hamiltonian path over the images.

Reads: ``embed/descriptors.zarr``.
Writes: ``order/order.parquet`` (:class:`OrderRow`: the path, then outliers) and
``order/similarity.zarr`` (:class:`SimilarityGroup`: top-k graph, dense M when small, and the
path weight against its provable upper bound).
"""

from __future__ import annotations

from pydantic import Field

from merg3r_flow.ordering.order import OrderOptions
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec


class OrderParams(OrderOptions):
    """Parameters of ``merg3r order`` (the ordering options, plus what is stored)."""

    store_dense_max_n: int = Field(
        4096, ge=0, description="store the dense similarity matrix up to this many images"
    )


def run(ctx: StageContext) -> StageResult:
    import numpy as np

    from merg3r_flow.ordering.order import order_images
    from merg3r_flow.ordering.similarity import similarity_matrix, topk_graph
    from merg3r_flow.schemas.artifacts import DescriptorsGroup, OrderRow, SimilarityGroup
    from merg3r_flow.store import open_zarr, write_table, write_zarr

    params: OrderParams = ctx.params
    group, _attrs = open_zarr(ctx.inputs["embed"] / "descriptors.zarr", DescriptorsGroup)
    image_ids = np.asarray(group["image_ids"][:], np.int64)
    descriptors = np.asarray(group["descriptors"][:], np.float32)
    options = OrderOptions.model_validate(params.model_dump(exclude={"store_dense_max_n"}))
    result = order_images(descriptors, options)

    n = len(image_ids)
    path, outliers = result.path, result.outliers
    sim_next = [None if not np.isfinite(v) else float(v) for v in result.similarity_to_next]
    write_table(
        ctx.out_dir / "order.parquet",
        OrderRow,
        {
            "rank": list(range(len(path))) + [None] * len(outliers),
            "image_id": image_ids[np.concatenate([path, outliers]).astype(np.int64)],
            "similarity_to_next": sim_next + [None] * len(outliers),
            "is_outlier": [False] * len(path) + [True] * len(outliers),
            "outlier_reason": [None] * len(path) + list(result.outlier_reasons),
        },
    )
    k = min(params.k, max(n - 1, 1))
    arrays: dict[str, np.ndarray] = {"image_ids": image_ids}
    if n > 1:
        graph = topk_graph(descriptors, k, params.block_size)
        arrays["neighbors"], arrays["neighbor_similarity"] = graph.indices, graph.scores
    else:
        arrays["neighbors"] = np.zeros((n, 0), np.int64)
        arrays["neighbor_similarity"] = np.zeros((n, 0), np.float32)
    if n <= params.store_dense_max_n:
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
    write_zarr(ctx.out_dir / "similarity.zarr", SimilarityGroup, attrs, arrays, chunks=chunks)
    return StageResult(
        outputs=["order.parquet", "similarity.zarr"],
        summary={
            "images": n,
            "outliers": len(outliers),
            "path_weight": round(float(result.path_weight), 4),
            "upper_bound": round(float(result.upper_bound), 4),
            "gap": round(float(result.gap), 4),
        },
    )


SPEC = StageSpec(
    name="order",
    help="Order the images into a pseudo-video (max-similarity Hamiltonian path).",
    params=OrderParams,
    upstream=("embed",),
    run=run,
)
