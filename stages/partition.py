"""Stage ``partition``: overlapping subsets of the pseudo-video, small enough for one GPU.

Every large detached descriptor group of ``order`` (its ``group`` column) is partitioned on its
own (``split_groups``, ``min_group_images``; see :mod:`merg3r_flow.partitioning.partition`).

Reads: ``order/order.parquet`` and ``order/similarity.zarr``.
Writes: the artifacts of ``SPEC.outputs`` (the subsets, each with its group).
"""

from __future__ import annotations

from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.partitioning.partition import PartitionOptions
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.schemas.artifacts import SubsetRow

SUBSETS = ArtifactSpec(
    "subsets", "subsets.parquet", "table", SubsetRow,
    help="the overlapping subsets: one row per (subset, image), with each subset's group",
)  # fmt: skip


class PartitionParams(PartitionOptions):
    """Parameters of ``merg3r partition``."""


def run(ctx: StageContext) -> StageResult:
    import numpy as np

    from merg3r_flow.ordering.similarity import TopKGraph
    from merg3r_flow.partitioning.partition import partition_sequence
    from merg3r_flow.schemas.artifacts import OrderRow, SimilarityGroup, SubsetRow
    from merg3r_flow.store import open_zarr, read_table, write_table

    params: PartitionParams = ctx.params
    order = read_table(ctx.input_path("order", "order"), OrderRow)
    group, _attrs = open_zarr(ctx.input_path("order", "similarity"), SimilarityGroup)
    image_ids = np.asarray(group["image_ids"][:], np.int64)
    row_of = {int(v): i for i, v in enumerate(image_ids)}
    kept, kept_groups = [], []
    for i, out, g in zip(
        order.column("image_id").to_pylist(),
        order.column("is_outlier").to_pylist(),
        order.column("group").to_pylist(),
        strict=True,
    ):
        if not out:
            kept.append(row_of[int(i)])
            kept_groups.append(0 if g is None else int(g))
    path = np.asarray(kept, np.int64)  # order.parquet lists the path first, by rank
    groups = np.asarray(kept_groups, np.int64)
    similarity: np.ndarray | TopKGraph | None
    if "similarity" in group.array_keys():
        similarity = np.asarray(group["similarity"][:])
    elif group["neighbors"].shape[1] > 0:
        similarity = TopKGraph(
            np.asarray(group["neighbors"][:]), np.asarray(group["neighbor_similarity"][:])
        )
    else:
        similarity = None
    options = PartitionOptions.model_validate(params.model_dump())
    partition = partition_sequence(path, options, similarity, groups)
    rows = partition.records()
    write_table(
        SUBSETS.at(ctx.out_dir),
        SubsetRow,
        {
            "subset_id": [r["subset"] for r in rows],
            "position": [r["position"] for r in rows],
            "image_id": [int(image_ids[r["image"]]) for r in rows],
            "is_overlap": [r["is_overlap"] for r in rows],
            "group": [r["group"] for r in rows],
        },
    )
    sizes = [len(s) for s in partition.subsets]
    split = sorted(set(partition.groups))
    return StageResult(
        outputs=[SUBSETS.path],
        summary={
            "subsets": len(sizes),
            "images": partition.n_images,
            # order's detached descriptor groups that were partitioned on their own (order's
            # "groups" counts every detached group, split or not)
            "partitioned_groups": len(split),
            "min_size": min(sizes),
            "max_size": max(sizes),
            "subsets_per_group": {str(g): partition.groups.count(g) for g in split},
            "refined": partition.refined,
        },
    )


SPEC = StageSpec(
    name="partition",
    help="Split the pseudo-video into overlapping interleaved subsets.",
    params=PartitionParams,
    upstream=("order",),
    run=run,
    outputs=(SUBSETS,),
)
