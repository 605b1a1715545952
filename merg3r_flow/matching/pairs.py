"""Which image pairs to match: the paper's per-subset k-NN rule, the pseudo-video variant, and
their union (:func:`union_pairs`, the ``match`` stage's default).

Per-subset k-NN rule (MERG3R, Sec. 3.4): within every subset, each frame (in subset order) walks
its neighbours by decreasing similarity, restricted to the subset's frames, and takes the first
``k`` whose pair has not been matched yet (in either direction, in this or any earlier subset);
an already-matched pair is skipped and the next nearest neighbour taken instead. Each frame
thus starts at most ``k`` new pairs per subset it belongs to (exactly ``k`` while enough
unmatched partners remain), so the total is at most ``k * sum(|S|)``: linear in N for subsets
of bounded size. Frames can still appear in more than ``k`` pairs (chosen by others).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from merg3r_flow.errors import InputError
from merg3r_flow.ordering.similarity import TopKGraph


@dataclass(frozen=True)
class PairList:
    """Deduplicated image pairs.

    Attributes:
        pairs: [P, 2] int64 global image indices, ``pairs[:, 0] < pairs[:, 1]``, unique rows,
            in the order they were chosen.
        subset: [P] int64 index (into the given subset list) of the subset that chose the pair;
            -1 for rules without subsets (pseudo video).
    """

    pairs: np.ndarray
    subset: np.ndarray

    def __len__(self) -> int:
        return int(self.pairs.shape[0])


def _ranked_from_descriptors(members: np.ndarray, descriptors: np.ndarray) -> list[np.ndarray]:
    """Per member, the other members by decreasing cosine similarity (ties: lower index)."""
    d = np.asarray(descriptors[members], np.float64)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    sim = d @ d.T
    np.fill_diagonal(sim, -np.inf)
    order = np.argsort(-sim, axis=1, kind="stable")[:, :-1]  # self is last
    return [members[row] for row in order]


def _ranked_from_graph(members: np.ndarray, graph: TopKGraph) -> list[np.ndarray]:
    """Per member, its top-k graph row restricted to the subset's other members (row order)."""
    inside = np.zeros(graph.n, bool)
    inside[members] = True
    out = []
    for i in members:
        row = graph.indices[i]
        out.append(row[inside[row] & (row != i)])
    return out


def subset_knn_pairs(
    subsets: Sequence[np.ndarray],
    *,
    graph: TopKGraph | None = None,
    descriptors: np.ndarray | None = None,
    k: int = 5,
) -> PairList:
    """The paper's pair rule over all subsets (see the module docstring).

    Args:
        subsets: per subset, [T_s] int global image indices (frames in subset order; subsets
            may overlap).
        graph: the global top-k similarity graph (rows sorted by decreasing similarity); the
            neighbours of a frame are its row restricted to the subset. A graph with few
            neighbours per row gives fewer than ``k`` pairs to frames whose row leaves the
            subset early.
        descriptors: alternatively [N, D] global image descriptors: the exact cosine k-NN
            within each subset is computed (T_s x T_s per subset). Exactly one of ``graph`` and
            ``descriptors`` must be given.
        k: most new partners a frame starts per subset (paper: 5).

    Returns:
        the deduplicated pairs with the subset that chose each.
    """
    if (graph is None) == (descriptors is None):
        raise ValueError("subset_knn_pairs: give exactly one of graph and descriptors")
    if k < 1:
        raise InputError(f"matching pairs k={k}: must be at least 1")
    n = graph.n if graph is not None else int(np.asarray(descriptors).shape[0])
    done: set[tuple[int, int]] = set()
    pairs: list[tuple[int, int]] = []
    origin: list[int] = []
    for s, members in enumerate(subsets):
        members = np.asarray(members, np.int64)
        if members.size and (members.min() < 0 or members.max() >= n):
            raise InputError(f"subset {s} holds image indices outside 0..{n - 1}")
        if members.size < 2:
            continue
        ranked = (
            _ranked_from_graph(members, graph)
            if graph is not None
            else _ranked_from_descriptors(members, np.asarray(descriptors))
        )
        for i, neighbours in zip(members.tolist(), ranked, strict=True):
            taken = 0
            for j in neighbours.tolist():
                if taken == k:
                    break
                key = (i, j) if i < j else (j, i)
                if key in done:
                    continue  # matched already (either direction): take the next neighbour
                done.add(key)
                pairs.append(key)
                origin.append(s)
                taken += 1
    arr = np.array(pairs, np.int64).reshape(-1, 2)
    return PairList(arr, np.array(origin, np.int64))


def pseudo_video_pairs(path: np.ndarray, skips: Sequence[int] = (1, 2, 4, 8)) -> PairList:
    """Pairs of frames ``skip`` apart along an ordering path (the paper's pseudo-video ablation).

    Args:
        path: [N] int image indices in path order.
        skips: the offsets along the path (1 = adjacent frames).

    Returns:
        the deduplicated pairs (``subset`` is -1), ordered by skip then path position.
    """
    path = np.asarray(path, np.int64).reshape(-1)
    if any(s < 1 for s in skips):
        raise InputError(f"pseudo-video skips {tuple(skips)}: every skip must be >= 1")
    chunks = [np.stack([path[:-s], path[s:]], axis=1) for s in skips if s < path.size]
    if not chunks:
        return PairList(np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    allp = np.sort(np.concatenate(chunks), axis=1)
    allp = allp[allp[:, 0] != allp[:, 1]]
    _, first = np.unique(allp, axis=0, return_index=True)
    keep = np.sort(first)
    return PairList(allp[keep], np.full(keep.size, -1, np.int64))


def union_pairs(first: PairList, second: PairList) -> PairList:
    """The pairs of ``first`` (in order, with their subsets) followed by those of ``second``
    that ``first`` lacks (in order, with theirs); both must hold sorted rows (a < b) in the same
    index space."""
    if len(second) == 0:
        return first
    if len(first) == 0:
        return second
    seen = {(int(a), int(b)) for a, b in first.pairs}
    new = np.array([(int(a), int(b)) not in seen for a, b in second.pairs], bool)
    return PairList(
        np.concatenate([first.pairs, second.pairs[new]]).astype(np.int64),
        np.concatenate([first.subset, second.subset[new]]).astype(np.int64),
    )


def lost_image_pairs(
    lost: np.ndarray, registered: np.ndarray, descriptors: np.ndarray, k: int
) -> PairList:
    """Pairs that let ``track`` register the images ``align`` left out: each lost image with
    its ``k`` most similar registered images (cosine of the global descriptors; ties: lower
    index), and with its ``k`` most similar other lost images (their tracks then connect
    through one another).

    Args:
        lost: [A] indices (into ``descriptors``) of the images without an aligned camera.
        registered: [B] indices of the registered images.
        descriptors: [N, D] global descriptors.
        k: partners per lost image and kind.

    Returns:
        sorted rows (a < b) in the index space of ``descriptors``, subset -1, no repeats.
    """
    lost = np.asarray(lost, np.int64)
    registered = np.asarray(registered, np.int64)
    if not len(lost) or k < 1:
        return PairList(np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    d = np.asarray(descriptors, np.float64)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    rows = []
    for others, exclude_self in ((registered, False), (lost, True)):
        if not len(others):
            continue
        sim = d[lost] @ d[others].T
        if exclude_self:
            np.fill_diagonal(sim, -np.inf)
        kk = min(k, len(others) - (1 if exclude_self else 0))
        if kk < 1:
            continue
        nearest = np.argsort(-sim, axis=1, kind="stable")[:, :kk]
        a = np.repeat(lost, kk)
        b = others[nearest.reshape(-1)]
        rows.append(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1))
    if not rows:
        return PairList(np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    allp = np.concatenate(rows)
    _, first = np.unique(allp, axis=0, return_index=True)
    keep = np.sort(first)
    return PairList(allp[keep], np.full(keep.size, -1, np.int64))
