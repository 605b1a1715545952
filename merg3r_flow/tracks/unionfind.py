"""Multi-view tracks from verified pairwise matches: connected components of the
(image, keypoint) nodes, then splitting of tracks that hold two keypoints of one image.

Components come from :func:`merg3r_flow.graphs.component_labels` (scipy's sparse-graph
labelling, so millions of matches take seconds). A component with two different keypoints of
one image is inconsistent; it is rebuilt by a greedy union (:class:`merg3r_flow.graphs.UnionFind`)
over its own edges in decreasing match score that refuses any union joining two keypoints of
one image (the weakest conflicting edges are dropped). Only conflicting components go through
this slower step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from merg3r_flow.graphs import (
    UnionFind,
    component_labels,
    index_dtype,
    integer_ids,
    smallest_member,
)


@dataclass(frozen=True)
class TrackGraph:
    """Tracks as observations.

    Attributes:
        track: [O] int64 track id of each observation (0..L-1); observations are sorted by
            (image, keypoint) and tracks numbered by their representative node.
        image: [O] int64 image index of each observation.
        keypoint: [O] int64 keypoint index (into that image's features).
        num_tracks: L.
        conflicting: components that held two keypoints of one image (before splitting).
        removed_edges: match edges dropped while splitting them.
        dropped_singletons: observations left alone by splitting (not in any track).
    """

    track: np.ndarray
    image: np.ndarray
    keypoint: np.ndarray
    num_tracks: int
    conflicting: int
    removed_edges: int
    dropped_singletons: int

    def lengths(self) -> np.ndarray:
        """[L] observations per track."""
        return np.bincount(self.track, minlength=self.num_tracks)


def connected_components(num_nodes: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[num_nodes] int64 component label (the smallest node id of the component) per node.

    :func:`merg3r_flow.graphs.component_labels` with every component named by its smallest
    node, so labels live in node-id space (the splitting below names new tracks by nodes too).
    """
    labels = component_labels(num_nodes, u, v)
    return smallest_member(labels)[labels]


def _node_ids(
    i0: np.ndarray, k0: np.ndarray, i1: np.ndarray, k1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Node ids of the edges' (image, keypoint) ends, numbered in (image, keypoint) order.

    Without a sort of the 2E ends (``np.unique`` holds five copies of them): every image gets a
    block of ``max keypoint + 1`` slots, the ends mark their slots, and the marked slots are
    numbered in order.

    Returns:
        ``(eu, ev)`` [E] node ids of each edge's ends (int32 while the slots fit in it, else
        int64), and per node its image and keypoint ([V] int64).
    """
    n_images = int(max(i0.max(), i1.max())) + 1
    top = np.zeros(n_images, np.int64)
    np.maximum.at(top, i0, k0)
    np.maximum.at(top, i1, k1)
    offset = np.concatenate([[0], np.cumsum(top + 1)])
    # slots and node ids in int32 where they fit: E edges hold 4 bytes per end, not 8
    slot = index_dtype(int(offset[-1]))
    slot_offset = offset.astype(slot)
    used = np.zeros(int(offset[-1]), bool)
    ends = []
    for images, keypoints in ((i0, k0), (i1, k1)):
        s = slot_offset[images]
        np.add(s, keypoints, out=s, casting="unsafe")  # fits: offset[-1] < the slot's range
        used[s] = True
        ends.append(s)
    number = np.cumsum(used, dtype=slot) - 1
    slots = np.flatnonzero(used)
    node_image = np.searchsorted(offset, slots, side="right") - 1
    eu, ev = (number[s] for s in ends)
    return eu, ev, node_image, slots - offset[node_image]


def _split_component(
    nodes: np.ndarray, node_image: np.ndarray, eu: np.ndarray, ev: np.ndarray, w: np.ndarray
) -> tuple[dict[int, int], int]:
    """Greedy conflict-free union of one component's edges (strongest first).

    Args:
        nodes: [n] the component's node ids, ascending; eu, ev, w: [e] its edges and scores.

    Returns:
        node -> its root node (of the merged set that kept the larger image set; the first
        end of the edge on a tie), and the number of edges refused.
    """
    node_list = [int(n) for n in nodes]
    local = {n: i for i, n in enumerate(node_list)}
    uf = UnionFind(len(node_list))
    images = [{int(node_image[n])} for n in node_list]  # per local root

    refused = 0
    for k in np.argsort(-w, kind="stable"):
        a, b = uf.find(local[int(eu[k])]), uf.find(local[int(ev[k])])
        if a == b:
            continue
        if images[a] & images[b]:
            refused += 1
            continue
        if len(images[a]) < len(images[b]):
            a, b = b, a
        uf.union(b, a)  # a stays the root
        images[a] |= images[b]
        images[b] = set()
    return {n: node_list[uf.find(i)] for i, n in enumerate(node_list)}, refused


def build_tracks(
    image0: np.ndarray,
    keypoint0: np.ndarray,
    image1: np.ndarray,
    keypoint1: np.ndarray,
    score: np.ndarray | None = None,
) -> TrackGraph:
    """Tracks from verified matches given as flat edge arrays.

    Args:
        image0, keypoint0: [E] int image and keypoint index of every match's first end.
        image1, keypoint1: [E] int the second end.
        score: [E] match confidence (larger is stronger), used to decide which edges to drop
            in conflicting tracks; uniform when None.

    Returns:
        the observations of every track of two or more observations (see :class:`TrackGraph`).
    """
    # integer arrays stay in their own width (int32 ids keep the edges at 4 bytes per index)
    i0, k0, i1, k1 = (integer_ids(a) for a in (image0, keypoint0, image1, keypoint1))
    e = i0.size
    w = np.ones(e, np.float32) if score is None else np.asarray(score, np.float32)
    if e == 0:
        z = np.zeros(0, np.int64)
        return TrackGraph(z, z, z, 0, 0, 0, 0)
    if not (i0.size == k0.size == i1.size == k1.size == w.size):
        raise ValueError("build_tracks: edge arrays must all have the same length")
    lo = min(i0.min(), i1.min(), k0.min(), k1.min())
    if lo < 0 or max(i0.max(), i1.max(), k0.max(), k1.max()) >= 2**31:
        raise ValueError("build_tracks: image and keypoint indices must be in [0, 2^31)")
    eu, ev, node_image, node_kp = _node_ids(i0, k0, i1, k1)
    del i0, k0, i1, k1
    self_loop = eu == ev
    if self_loop.any():
        eu, ev, w = eu[~self_loop], ev[~self_loop], w[~self_loop]
    del self_loop
    label = connected_components(len(node_image), eu, ev)

    # conflicts: a component holding two nodes of the same image
    order = np.lexsort((node_image, label))
    same = (label[order][1:] == label[order][:-1]) & (
        node_image[order][1:] == node_image[order][:-1]
    )
    bad_labels = np.unique(label[order][1:][same])
    removed = 0
    if bad_labels.size:
        bad = np.isin(label, bad_labels)
        edge_bad = bad[eu]
        bu, bv, bw = eu[edge_bad], ev[edge_bad], w[edge_bad]
        comp_of_edge = label[bu]
        eorder = np.argsort(comp_of_edge, kind="stable")
        bu, bv, bw, comp_of_edge = bu[eorder], bv[eorder], bw[eorder], comp_of_edge[eorder]
        starts = np.searchsorted(comp_of_edge, bad_labels, side="left")
        ends = np.searchsorted(comp_of_edge, bad_labels, side="right")
        nodes_sorted = np.argsort(label, kind="stable")
        lab_sorted = label[nodes_sorted]
        for c, s, t in zip(bad_labels, starts, ends, strict=True):
            lo, hi = np.searchsorted(lab_sorted, [c, c + 1])
            nodes = nodes_sorted[lo:hi]
            roots, refused = _split_component(nodes, node_image, bu[s:t], bv[s:t], bw[s:t])
            removed += refused
            for n, r in roots.items():
                label[n] = r
    # tracks of length >= 2, renumbered densely in node order
    _, dense, counts = np.unique(label, return_inverse=True, return_counts=True)
    dense = dense.reshape(-1)
    keep = counts[dense] >= 2
    singletons = int((~keep).sum())
    new_id = np.cumsum(np.concatenate([[0], (counts >= 2).astype(np.int64)]))[:-1]
    track = new_id[dense[keep]]
    return TrackGraph(
        track=track.astype(np.int64),
        image=node_image[keep],
        keypoint=node_kp[keep],
        num_tracks=int((counts >= 2).sum()),
        conflicting=int(bad_labels.size),
        removed_edges=int(removed),
        dropped_singletons=singletons,
    )
