"""Stage ``partition``: overlapping subsets of the pseudo-video, small enough for one GPU.

Every large detached descriptor group of ``order`` (its ``group`` column) is partitioned on its
own (``split_groups``, ``min_group_images``; see :mod:`merg3r_flow.partitioning.partition`).

``strategy: auto`` (the default) becomes the layout that ``infer-subset``'s geometry backend
reconstructs best (:attr:`merg3r_flow.backends.registry.BackendEntry.subsets`): ``interleave``
(the paper) for the feed-forward networks, ``sliding`` (contiguous stretches of the
pseudo-video) for the classical ``colmap`` backend. The choice is said at the start of the run
and recorded in the manifest (see :mod:`merg3r_flow.linked_defaults`). Interleaved subsets
also share ``anchors`` frames (default 4) wherever a sequence needs ``anchor_min_subsets`` (8)
or more subsets, so that ``align`` solves a pose graph with cycles rather than chaining along
a long chain of consecutive overlaps.

With ``sliding`` subsets, ``stride: auto`` (the default) measures how far the view moves between
neighbours of the pseudo-video (``embed``'s local features matched on a sample of path
neighbours, :mod:`merg3r_flow.partitioning.density`) and takes every s-th frame over s times the
stretch where frames are dense (s <= 4), so that each subset has the baseline a classical mapper
needs; photos and sparse video keep s = 1. The measured motion and the stride are in the
manifest's summary and said in the stage's summary line.

Reads: ``embed/features.zarr`` (only for ``stride: auto`` with sliding subsets),
``order/order.parquet`` and ``order/similarity.zarr``.
Writes: the artifacts of ``SPEC.outputs`` (the subsets, each with its group).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import Field, field_validator

from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.errors import ConfigError
from merg3r_flow.linked_defaults import LinkedDefault
from merg3r_flow.partitioning.partition import PartitionOptions
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.schemas.artifacts import SubsetRow
from merg3r_flow.stages.infer_subset import InferSubsetParams

if TYPE_CHECKING:
    import numpy as np

SUBSETS = ArtifactSpec(
    "subsets", "subsets.parquet", "table", SubsetRow,
    help="the overlapping subsets: one row per (subset, image), with each subset's group",
)  # fmt: skip


class PartitionParams(PartitionOptions):
    """Parameters of ``merg3r partition``."""

    strategy: Literal["auto", "interleave", "sliding", "graph"] = Field(  # type: ignore[assignment]
        "auto",
        description="interleave (the paper: every subset spans the scene), sliding (contiguous "
        "stretches of the pseudo-video) or graph (spectral clusters of the similarity graph); "
        "auto: the one infer-subset's backend reconstructs best (interleave for vggt, pi3 and "
        "simulated, sliding for colmap)",
    )
    anchors: int | None = Field(  # type: ignore[assignment]
        None,
        ge=0,
        description="A, frames evenly spaced along the pseudo-video added to every interleaved "
        "subset where a sequence needs at least anchor_min_subsets subsets, so that align's "
        "subset graph has cycles instead of a chain (T counts them); None: 4 with interleave "
        "(at most (T - O) / 4), 0 otherwise (contiguous subsets could not register a far-away "
        "anchor)",
    )
    stride: int | Literal["auto"] = Field(  # type: ignore[assignment]
        "auto",
        description="sliding only: each subset takes every stride-th frame of a stretch about "
        "stride x T frames long (the pseudo-video walked in stride passes), the baseline a "
        "classical mapper needs where frames are dense; auto: from the image motion between "
        "path neighbours (embed's features on a sample of 48 pairs; 1 for photos and sparse "
        "video, at most 4; BENCHMARKS.md, 'Choosing the stride by the frame density'), 1 with "
        "interleave",
    )

    @field_validator("stride", mode="before")
    @classmethod
    def _stride_auto_or_at_least_one(cls, value: object) -> object:
        text = str(value).strip()
        if text == "auto":
            return "auto"
        if isinstance(value, bool) or not text.isdigit() or int(text) < 1:
            raise ValueError(f"stride must be an integer >= 1 or 'auto', got {value!r}")
        return int(text)


#: anchors of interleaved subsets when ``partition.anchors`` is not set
DEFAULT_ANCHORS = 4


def resolved_anchors(params: PartitionParams) -> int:
    """``params.anchors``, or its default for the (resolved) strategy: ``DEFAULT_ANCHORS`` with
    interleave, at most a quarter of the frames a subset holds beyond the overlap; 0 else."""
    if params.anchors is not None:
        return params.anchors
    if params.strategy != "interleave":
        return 0
    return min(DEFAULT_ANCHORS, (params.subset_size - params.overlap) // 4)


def resolved_stride(
    params: PartitionParams, path: np.ndarray, features: Path
) -> tuple[int, float | None]:
    """``params.stride``, or for ``auto`` the stride of the measured motion between path
    neighbours (sliding subsets of a path longer than one subset; 1 otherwise), and the
    motion (fraction of the image diagonal per step; None when not measured).

    Args:
        params: the stage's resolved parameters (strategy not ``auto``).
        path: [N] image ids in pseudo-video order.
        features: ``embed``'s ``features.zarr``, read only when the motion is measured.
    """
    from merg3r_flow.features.store import FeatureStore
    from merg3r_flow.partitioning.density import auto_stride, step_motion

    if params.stride != "auto":
        return int(params.stride), None
    if params.strategy != "sliding" or path.size <= params.subset_size:
        return 1, None
    motion = step_motion(path, FeatureStore(features, cache=4).features).median
    return auto_stride(motion), motion


def _preferred(backend: str) -> str:
    from merg3r_flow.backends.registry import preferred_subsets

    return preferred_subsets(backend)


def _why(strategy: str) -> str:
    if strategy == "sliding":
        return "classical SfM maps neighbouring views; --set partition.strategy=interleave to force"
    return f"{strategy} subsets for this backend; --set partition.strategy=sliding to force"


def run(ctx: StageContext[PartitionParams]) -> StageResult:
    import numpy as np

    from merg3r_flow.ordering.similarity import TopKGraph
    from merg3r_flow.partitioning.partition import partition_sequence
    from merg3r_flow.schemas.artifacts import OrderRow, SimilarityGroup, SubsetRow
    from merg3r_flow.store import open_zarr, read_table, write_table

    params = ctx.params
    if params.strategy == "auto":
        raise ConfigError(
            "partition.strategy is 'auto': resolve it with the stage's linked defaults"
        )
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
    features = ctx.input_path("embed", "features")
    stride, motion = resolved_stride(params, image_ids[path], features)
    options = PartitionOptions.model_validate(
        {**params.model_dump(), "anchors": resolved_anchors(params), "stride": stride}
    )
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
            "strategy": options.strategy,
            "refined": partition.refined,
            "anchors": options.anchors,
            "stride": options.stride,
            # median image motion per path step (fraction of the diagonal), when measured
            "step_motion": None if motion is None or math.isinf(motion) else round(motion, 5),
        },
    )


SPEC = StageSpec(
    name="partition",
    help="Split the pseudo-video into overlapping subsets (interleaved or contiguous).",
    params=PartitionParams,
    upstream=("embed", "order"),
    run=run,
    linked_defaults=(
        LinkedDefault("strategy", "infer-subset", InferSubsetParams, "backend", _preferred, _why),
    ),
    outputs=(SUBSETS,),
)
