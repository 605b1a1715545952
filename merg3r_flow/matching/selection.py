"""The ``match`` stage's pairs, chosen from the upstream artifacts.

:func:`select_pairs` applies the pair rules of :mod:`merg3r_flow.matching.pairs` (per-subset
k-NN, pseudo video, or their union) to the registered images of ``order``, ``partition`` and
``embed``'s artifacts; :func:`lost_images` and :func:`select_lost_pairs` find the images that a
subset was given but ``align`` left without a camera, and pair each with similar registered and
lost images (:func:`merg3r_flow.matching.pairs.lost_image_pairs`).

Reads: ``order/order.parquet``, ``order/similarity.zarr`` (``neighbours="graph"``),
``embed/descriptors.zarr``, ``partition/subsets.parquet``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from merg3r_flow.results import AlignedImages

PairRule = Literal["knn+pseudo_video", "knn", "pseudo_video"]


def select_pairs(
    images: AlignedImages,
    *,
    order_dir: Path,
    partition_dir: Path,
    embed_dir: Path,
    rule: PairRule,
    k: int,
    skips: Sequence[int],
    neighbours: Literal["exact", "graph"],
    global_k: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """[P, 2] image-id pairs (a < b) and [P] choosing subset id (-1: pseudo video).

    Args:
        images: the registered images (``align``'s cameras); pairs hold only these.
        order_dir, partition_dir, embed_dir: the ``order``, ``partition`` and ``embed`` outputs.
        rule: ``"knn"``, ``"pseudo_video"`` or their union ``"knn+pseudo_video"``.
        k: new partners per frame and subset (k-NN rule).
        skips: path offsets of the pseudo-video pairs.
        neighbours: ``"exact"`` cosine k-NN of the global descriptors within each subset, or
            ``"graph"``: ``order``'s stored top-k similarity graph restricted to the subset.
        global_k: with the k-NN rule, also each registered image with its ``global_k`` most
            similar registered images of the whole collection (the same neighbours, over all
            images: the pairs between subsets that a contiguous partition keeps apart, such as
            the two ends of an orbit); their subset id is -1.
    """
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.matching.pairs import (
        PairList,
        pseudo_video_pairs,
        subset_knn_pairs,
        union_pairs,
    )
    from merg3r_flow.ordering.similarity import TopKGraph
    from merg3r_flow.schemas.artifacts import (
        DescriptorsGroup,
        OrderRow,
        SimilarityGroup,
        SubsetRow,
    )
    from merg3r_flow.store import open_zarr, read_table

    registered = set(images.image_ids.tolist())
    video = PairList(np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    if rule in ("pseudo_video", "knn+pseudo_video"):
        order = read_table(artifact_path(order_dir, "order", "order"), OrderRow).to_pylist()
        path = [
            r["image_id"]
            for r in sorted((r for r in order if r["rank"] is not None), key=lambda r: r["rank"])
            if r["image_id"] in registered
        ]
        result = pseudo_video_pairs(np.array(path, np.int64), skips)
        video = PairList(np.sort(result.pairs, axis=1), result.subset)
        if rule == "pseudo_video":
            return video.pairs, video.subset

    if neighbours == "graph":
        group, _ = open_zarr(artifact_path(order_dir, "order", "similarity"), SimilarityGroup)
        ids = np.asarray(group["image_ids"][:], np.int64)
        graph = TopKGraph(
            np.asarray(group["neighbors"][:], np.int64),
            np.asarray(group["neighbor_similarity"][:], np.float32),
        )
        source: dict[str, Any] = {"graph": graph}
    else:
        descriptors = artifact_path(embed_dir, "embed", "descriptors")
        group, _ = open_zarr(descriptors, DescriptorsGroup)
        ids = np.asarray(group["image_ids"][:], np.int64)
        source = {"descriptors": np.asarray(group["descriptors"][:], np.float32)}
    row = {int(i): n for n, i in enumerate(ids)}
    members: dict[int, list[tuple[int, int]]] = {}
    subsets_path = artifact_path(partition_dir, "partition", "subsets")
    for r in read_table(subsets_path, SubsetRow).to_pylist():
        if r["image_id"] in registered and r["image_id"] in row:
            members.setdefault(r["subset_id"], []).append((r["position"], row[r["image_id"]]))
    subset_ids = sorted(members)
    subsets = [np.array([m for _p, m in sorted(members[s])], np.int64) for s in subset_ids]
    result = subset_knn_pairs(subsets, k=k, **source)
    pairs = np.sort(ids[result.pairs], axis=1) if len(result) else np.zeros((0, 2), np.int64)
    chosen = np.array(subset_ids, np.int64)[result.subset] if len(result) else result.subset
    both = union_pairs(PairList(pairs, chosen), video)
    if global_k > 0 and subsets:
        everyone = np.unique(np.concatenate(subsets))
        whole = subset_knn_pairs([everyone], k=global_k, **source)
        if len(whole):
            extra = PairList(np.sort(ids[whole.pairs], axis=1), np.full(len(whole), -1, np.int64))
            both = union_pairs(both, extra)
    return both.pairs, both.subset


def lost_images(partition_dir: Path, images: AlignedImages) -> np.ndarray:
    """[A] ids of the images given to a subset that ``align`` left without a camera, ascending
    (those with a global descriptor)."""
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.schemas.artifacts import SubsetRow
    from merg3r_flow.store import column_numpy, read_table

    subsets = artifact_path(partition_dir, "partition", "subsets")
    table = read_table(subsets, SubsetRow, columns=["image_id"])
    given = np.unique(column_numpy(table.column("image_id"))).astype(np.int64)
    return np.setdiff1d(given, images.image_ids).astype(np.int64)


def select_lost_pairs(
    embed_dir: Path, images: AlignedImages, lost: np.ndarray, lost_k: int
) -> np.ndarray:
    """[P, 2] image-id pairs (a < b) of every lost image with its ``lost_k`` most similar
    registered and ``lost_k`` most similar lost images
    (:func:`merg3r_flow.matching.pairs.lost_image_pairs`)."""
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.matching.pairs import lost_image_pairs
    from merg3r_flow.schemas.artifacts import DescriptorsGroup
    from merg3r_flow.store import open_zarr

    group, _ = open_zarr(artifact_path(embed_dir, "embed", "descriptors"), DescriptorsGroup)
    ids = np.asarray(group["image_ids"][:], np.int64)
    row = {int(i): n for n, i in enumerate(ids.tolist())}
    lost_rows = np.array([row[i] for i in lost.tolist() if i in row], np.int64)
    reg_rows = np.array([row[i] for i in images.image_ids.tolist() if i in row], np.int64)
    result = lost_image_pairs(
        lost_rows, reg_rows, np.asarray(group["descriptors"][:], np.float32), lost_k
    )
    return np.sort(ids[result.pairs], axis=1) if len(result) else np.zeros((0, 2), np.int64)
