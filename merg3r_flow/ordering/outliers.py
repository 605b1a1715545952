"""Detection of images that do not belong to the scene, from the similarity distribution.

Two rules, both on the exact top-k graph (so they work from descriptors, a dense M or a graph):

1. Isolated image: its *affinity* (mean of its ``k`` best similarities) is close to the
   *background* level b, the median similarity of random image pairs (``background_pairs``
   seeded pairs): with A the median affinity, image i is isolated when
   ``affinity_i < b + min_contrast * (A - b)``. A frame from another scene, or a blank one, is
   about as similar to its best matches as unrelated images are to each other. The contrast is
   relative, so it does not depend on how tightly a descriptor packs its cosines. The default
   contrast 0.25 is conservative: at 0.5, genuine views were removed on lego_synthetic (3),
   temple_ring (1) and a house walk-through (2 frames, and none of its 10 distractors). From a
   top-k
   graph alone b is unknown; there the rule is a robust z-score instead,
   ``affinity < A - z * 1.4826 * MAD`` (MAD = median absolute deviation).
2. Detached group: images linked to each other but not to the scene (several distractors from
   one other place, a run of near-blank frames, which resemble each other). Images are linked
   by their top-k edges of similarity >= the *group threshold* ``b + group_contrast * (A - b)``
   (0.5); every connected component other than the largest with at most
   ``group_max_fraction * N`` images whose best similarity to any other image (checked over all
   pairs, not only the top-k) is below the isolation threshold is removed. Larger detached
   groups stay: descriptor similarity alone cannot tell a second, unrelated place from a part
   of the scene that merely looks different (on temple_ring, 4 of the 16 ring views link to the
   rest at 0.015 against a group threshold of 0.082, yet they register with the others).
   Whether such a group is disconnected is decided geometrically downstream: subsets
   reconstruct their largest model and ``align`` keeps the largest connected component;
   ``export/images.parquet`` reports the images left out. ``group_max_fraction = 0.5``
   removes every detached group but the largest here already.
3. Group labels: the groups kept are labelled in :attr:`OutlierReport.groups`, so that
   ``partition`` can reconstruct a large detached group on its own. Two components are linked
   when any pair across them (over all pairs, not only the top-k) is >= the group threshold; the
   linked components form one group (the connected components of the full thresholded
   similarity graph). Group 0 holds the largest component and everything linked to it; the other
   groups are numbered 1, 2, ... by size (largest first; ties: the smallest image index first);
   removed images are -1. Without detection (fewer than ``min_images`` images, or ``order``'s
   ``outliers`` off) every kept image is in group 0.

Cost: the links of every component other than the largest are checked against all other
images, O(N (N - N_largest)) similarities in blocks of 1024 x 4096 (nothing when the top-k graph
is connected).

Images with an all-zero descriptor are removed first (reason ``"zero descriptor"``). Below
``min_images`` (32) nothing else is removed: with few images, a view of the far side of an
object is as dissimilar to its best matches as a distractor would be.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.graphs import component_labels, smallest_member
from merg3r_flow.ordering.oracle import GraphSimilarity, Similarity, as_similarity
from merg3r_flow.ordering.similarity import TopKGraph


class OutlierOptions(BaseModel):
    """Options of :func:`detect_outliers`."""

    model_config = ConfigDict(extra="forbid")

    k: int = Field(5, ge=1, description="neighbours in an image's affinity")
    min_contrast: float = Field(
        0.25,
        ge=0,
        le=1,
        description="isolated (and a small detached group removed) below this fraction of the "
        "way from b to A",
    )
    group_contrast: float = Field(
        0.5,
        ge=0,
        le=1,
        description="images link into one group at or above this fraction of the way from b "
        "to A (the group graph and labels)",
    )
    background_pairs: int = Field(20_000, ge=100, description="random pairs estimating b")
    z: float = Field(6.0, gt=0, description="robust z-score rule (top-k graph input only)")
    seed: int = Field(0, description="seed of the background pair sample")
    group_max_fraction: float = Field(
        0.05,
        ge=0,
        le=0.5,
        description="largest detached group removed, as a fraction of N (0.5: every group but "
        "the largest; larger groups are left to the geometric stages)",
    )
    min_images: int = Field(
        32,
        ge=3,
        description="no detection below this many images (in a small scene a kept distractor "
        "costs little, a removed view much: temple_ring's 16 and a 13-frame turntable each "
        "lost a genuine view at 8)",
    )


@dataclass(frozen=True)
class OutlierReport:
    """Images removed from the sequence.

    Attributes:
        indices: [M] int64 removed image indices (sorted).
        reasons: M one-line reasons, matching ``indices``.
        affinity: [N] float64 mean top-k similarity of every image.
        threshold: the isolation threshold on the affinity (nan when detection did not run).
        groups: [N] int64 detached-group label of every image (module docstring, rule 3): 0 for
            the largest group and every image linked to it, 1, 2, ... for the other detached
            groups kept (largest first), -1 for removed images.
    """

    indices: np.ndarray
    reasons: tuple[str, ...]
    affinity: np.ndarray
    threshold: float
    groups: np.ndarray

    @property
    def group_sizes(self) -> list[int]:
        """Images per group, indexed by group label (group 0 first)."""
        kept = self.groups[self.groups >= 0]
        return np.bincount(kept).astype(int).tolist() if kept.size else []

    def kept(self, n: int) -> np.ndarray:
        """[N - M] int64 indices of the images kept, in increasing order."""
        mask = np.ones(n, bool)
        mask[self.indices] = False
        return np.flatnonzero(mask).astype(np.int64)


def _links(
    sim: Similarity, labels: np.ndarray, alive: np.ndarray, lab: int, n_labels: int
) -> np.ndarray:
    """[n_labels] best similarity of component ``lab``'s images to each other component's
    images over all pairs (-inf for ``lab`` itself and for empty components)."""
    if isinstance(sim, GraphSimilarity):
        return _graph_links(sim, labels, alive, lab, n_labels)
    members = np.flatnonzero(alive & (labels == lab))
    outside = np.flatnonzero(alive & (labels != lab))
    best = np.full(n_labels, -np.inf)
    for a in range(0, outside.size, 4096):
        cols = outside[a : a + 4096]
        col_best = np.full(cols.size, -np.inf)
        for b in range(0, members.size, 1024):
            col_best = np.maximum(col_best, sim.block(members[b : b + 1024], cols).max(axis=0))
        np.maximum.at(best, labels[cols], col_best)
    return best


def _graph_links(
    sim: GraphSimilarity, labels: np.ndarray, alive: np.ndarray, lab: int, n_labels: int
) -> np.ndarray:
    """:func:`_links` from a top-k graph alone, in O(N k): the listed pairs are its edges, every
    other pair reads ``sim.missing``."""
    g = sim.graph
    src = np.repeat(np.arange(g.n), g.k)
    dst = g.indices.reshape(-1)
    val = g.scores.reshape(-1).astype(np.float64)
    ok = (dst >= 0) & alive[src] & alive[np.maximum(dst, 0)]
    src, dst, val = src[ok], dst[ok], val[ok]
    best = np.full(n_labels, -np.inf)
    present = np.unique(labels[alive])
    best[present] = sim.missing
    for a, b in ((src, dst), (dst, src)):
        cross = (labels[a] == lab) & (labels[b] != lab)
        np.maximum.at(best, labels[b[cross]], val[cross])
    best[lab] = -np.inf
    return best


def _group_labels(
    labels: np.ndarray, alive: np.ndarray, main: int, links: dict[int, np.ndarray], threshold: float
) -> np.ndarray:
    """[N] int64 group of every alive image (-1 elsewhere): linked components merged, the group
    of ``main`` first, then by size (descending) and smallest image index."""
    live = set(links) | {main}
    src: list[int] = []
    dst: list[int] = []
    for lab, best in links.items():
        for other in np.flatnonzero(best >= threshold).tolist():
            if other not in live:
                continue  # a removed component (only reachable with asymmetric similarities)
            src.append(lab)
            dst.append(int(other))
    # every group is named by (its root is) its smallest component label
    group = component_labels(
        int(labels.max()) + 1, np.array(src, np.int64), np.array(dst, np.int64)
    )
    root_of = smallest_member(group)[group]
    idx = np.flatnonzero(alive)
    root = root_of[labels[idx]]
    clusters: dict[int, list[int]] = {}
    for i, r in zip(idx.tolist(), root.tolist(), strict=True):
        clusters.setdefault(r, []).append(i)
    main_root = int(root_of[main])
    rest = sorted((r for r in clusters if r != main_root), key=lambda r: (-len(clusters[r]), r))
    rank = {main_root: 0} | {r: g for g, r in enumerate(rest, start=1)}
    groups = np.full(labels.size, -1, np.int64)
    for r, members in clusters.items():
        groups[members] = rank[r]
    return groups


def detect_outliers(
    similarity: np.ndarray | TopKGraph | Similarity,
    options: OutlierOptions | None = None,
    zero_rows: np.ndarray | None = None,
) -> OutlierReport:
    """Find images that do not belong (see module docstring).

    Args:
        similarity: dense [N, N] matrix, exact top-k graph, or Similarity.
        options: detection options.
        zero_rows: optional [N] bool, images whose descriptor is all zeros.
    """
    opts = options or OutlierOptions()
    sim = as_similarity(similarity)
    n = sim.n
    removed: dict[int, str] = {}
    if zero_rows is not None:
        for i in np.flatnonzero(zero_rows).tolist():
            removed[i] = "zero descriptor"
    if n < opts.min_images:
        idx = np.array(sorted(removed), np.int64)
        groups = np.zeros(n, np.int64)
        groups[idx] = -1
        return OutlierReport(
            idx, tuple(removed[i] for i in idx.tolist()), np.full(n, np.nan), np.nan, groups
        )
    graph = sim.neighbours(min(opts.k, n - 1))
    affinity = graph.scores.astype(np.float64).mean(axis=1)
    valid = np.ones(n, bool)
    valid[list(removed)] = False
    live = np.flatnonzero(valid)
    med = float(np.median(affinity[live]))
    if sim.exact:
        rng = np.random.default_rng(opts.seed)
        i = live[rng.integers(0, live.size, opts.background_pairs)]
        j = live[rng.integers(0, live.size, opts.background_pairs)]
        diff = i != j
        background = float(np.median(sim.pairs(i[diff], j[diff])))
        threshold = background + opts.min_contrast * (med - background)
        group_threshold = background + opts.group_contrast * (med - background)
        rule = f"background {background:.3f}, median affinity {med:.3f}"
    else:
        mad = float(np.median(np.abs(affinity[live] - med)))
        threshold = group_threshold = med - opts.z * max(1.4826 * mad, 1e-6)
        rule = f"robust z {opts.z:g}, median affinity {med:.3f}"
    for i in np.flatnonzero(valid & (affinity < threshold)).tolist():
        removed[i] = (
            f"isolated: mean top-{graph.k} similarity {affinity[i]:.3f} < threshold "
            f"{threshold:.3f} ({rule})"
        )
    # Detached groups among the remaining images.
    alive = np.ones(n, bool)
    alive[list(removed)] = False
    src = np.repeat(np.arange(n), graph.k)
    dst = graph.indices.reshape(-1)
    ok = (graph.scores.reshape(-1) >= group_threshold) & alive[src] & alive[dst]
    labels = component_labels(n, src[ok], dst[ok])
    groups = np.full(n, -1, np.int64)
    if alive.any():
        sizes = np.bincount(labels[alive], minlength=labels.max() + 1)
        main = int(np.argmax(sizes))
        limit = opts.group_max_fraction * n
        others = [lab for lab in np.flatnonzero(sizes > 0).tolist() if lab != main]
        links = {lab: _links(sim, labels, alive, lab, sizes.size) for lab in others}
        for lab in others:
            best_link = float(links[lab].max())
            if sizes[lab] > limit or best_link >= threshold:
                continue  # large, or linked to the rest beyond the top-k lists: kept
            members = np.flatnonzero(alive & (labels == lab))
            for i in members.tolist():
                removed[i] = (
                    f"detached group of {members.size} image(s), not linked to the largest "
                    f"group ({int(sizes[main])} images): best similarity to the rest "
                    f"{best_link:.3f} < threshold {threshold:.3f}; reconstruct it separately"
                )
            alive[members] = False
            del links[lab]  # nothing links to it (links are symmetric)
        groups = _group_labels(labels, alive, main, links, group_threshold)
    idx = np.array(sorted(removed), np.int64)
    return OutlierReport(idx, tuple(removed[i] for i in idx.tolist()), affinity, threshold, groups)
