"""Detection of images that do not belong to the scene, from the similarity distribution.

Two rules, both on the exact top-k graph (so they work from descriptors, a dense M or a graph):

1. Isolated image: its *affinity* (mean of its ``k`` best similarities) is close to the
   *background* level b, the median similarity of random image pairs (``background_pairs``
   seeded pairs): with A the median affinity, image i is isolated when
   ``affinity_i < b + min_contrast * (A - b)``. A frame from another scene, or a blank one, is
   about as similar to its best matches as unrelated images are to each other. The contrast is
   relative, so it does not depend on how tightly a descriptor packs its cosines. From a top-k
   graph alone b is unknown; there the rule is a robust z-score instead,
   ``affinity < A - z * 1.4826 * MAD`` (MAD = median absolute deviation).
2. Detached group: images linked to each other but not to the scene (several distractors from
   one other place, a run of near-blank frames, which resemble each other). Images are linked
   by their top-k edges of similarity >= the isolation threshold above; every connected
   component other than the largest with at most ``group_max_fraction * N`` images whose best
   similarity to any other image (checked over all pairs, not only the top-k) is below the
   threshold is removed. Larger detached groups stay: descriptor similarity alone cannot tell
   a second, unrelated place from a part of the scene that merely looks different (on
   temple_ring, 4 of the 16 ring views link to the rest at 0.015 against a threshold of 0.082,
   yet they register with the others). Whether such a group is disconnected is decided
   geometrically downstream: subsets reconstruct their largest model and ``align`` keeps the
   largest connected component; ``export/images.parquet`` reports the images left out.
   ``group_max_fraction = 0.5`` removes every detached group but the largest here already.

Images with an all-zero descriptor are removed first (reason ``"zero descriptor"``). Below
``min_images`` (32) nothing else is removed: with few images, a view of the far side of an
object is as dissimilar to its best matches as a distractor would be.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.ordering.oracle import Similarity, as_similarity
from merg3r_flow.ordering.similarity import TopKGraph


class OutlierOptions(BaseModel):
    """Options of :func:`detect_outliers`."""

    model_config = ConfigDict(extra="forbid")

    k: int = Field(5, ge=1, description="neighbours in an image's affinity")
    min_contrast: float = Field(
        0.5, ge=0, le=1, description="isolated below this fraction of the way from b to A"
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
    """

    indices: np.ndarray
    reasons: tuple[str, ...]
    affinity: np.ndarray
    threshold: float

    def kept(self, n: int) -> np.ndarray:
        """[N - M] int64 indices of the images kept, in increasing order."""
        mask = np.ones(n, bool)
        mask[self.indices] = False
        return np.flatnonzero(mask).astype(np.int64)


def _components(n: int, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(src.size), (src, dst)), shape=(n, n))
    return connected_components(g, directed=False)[1]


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
        return OutlierReport(
            idx, tuple(removed[i] for i in idx.tolist()), np.full(n, np.nan), np.nan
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
        rule = f"background {background:.3f}, median affinity {med:.3f}"
    else:
        mad = float(np.median(np.abs(affinity[live] - med)))
        threshold = med - opts.z * max(1.4826 * mad, 1e-6)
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
    ok = (graph.scores.reshape(-1) >= threshold) & alive[src] & alive[dst]
    labels = _components(n, src[ok], dst[ok])
    sizes = np.bincount(labels[alive], minlength=labels.max() + 1)
    if sizes.size and alive.any():
        main = int(np.argmax(sizes))
        limit = opts.group_max_fraction * n
        for lab in np.flatnonzero((sizes > 0) & (sizes <= limit)).tolist():
            if lab == main:
                continue
            members = np.flatnonzero(alive & (labels == lab))
            outside = np.flatnonzero(alive & (labels != lab))
            best_link = max(
                float(sim.block(members, outside[a : a + 4096]).max())
                for a in range(0, outside.size, 4096)
            )
            if best_link >= threshold:
                continue  # linked to the rest beyond the top-k lists: part of the scene
            for i in members.tolist():
                removed[i] = (
                    f"detached group of {members.size} image(s), not linked to the largest "
                    f"group ({int(sizes[main])} images): best similarity to the rest "
                    f"{best_link:.3f} < threshold {threshold:.3f}; reconstruct it separately"
                )
    idx = np.array(sorted(removed), np.int64)
    return OutlierReport(idx, tuple(removed[i] for i in idx.tolist()), affinity, threshold)
