"""``local-vlad``: VLAD of the local features ``embed`` extracts once for every stage.

No second feature extraction: the codebook is learned (seeded k-means++ and Lloyd iterations)
on descriptors sampled from ``fit_images`` images spread evenly over the collection, and each
image's VLAD vector (signed square root, intra-normalised, L2-normalised; ``clusters * D``
values for D-dimensional local descriptors) is aggregated from its stored descriptors. With
SIFT (a CPU's default) the descriptors are RootSIFT; with ALIKED they are ALIKED's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.descriptors.vlad import kmeans, vlad
from merg3r_flow.errors import ConfigError, option_hint


class LocalVladOptions(BaseModel):
    """Options of the ``local-vlad`` backend.

    Attributes:
        clusters: codebook size K (descriptor dimension is K * D).
        fit_images: images whose descriptors the codebook is learned from.
        fit_descriptors_per_image: local descriptors drawn per fit image.
        kmeans_iterations: Lloyd iterations after k-means++ seeding.
        seed: seed of the k-means and the descriptor sampling.
    """

    model_config = ConfigDict(extra="forbid")

    clusters: int = Field(default=32, ge=2, le=1024)
    fit_images: int = Field(default=64, ge=1)
    fit_descriptors_per_image: int = Field(default=256, ge=8)
    kmeans_iterations: int = Field(default=20, ge=1)
    seed: int = 0


class LocalVladBackend:
    """Aggregates a :class:`~merg3r_flow.features.store.FeatureStore` (see the module doc)."""

    name = "local-vlad"
    from_local_features = True
    device = "cpu"

    def __init__(self, options: LocalVladOptions | None = None) -> None:
        self.options = options or LocalVladOptions()

    def dimension(self, descriptor_dim: int) -> int:
        return self.options.clusters * int(descriptor_dim)

    def describe_store(
        self,
        store: Any,
        out: Any,
        progress: Callable[[int, int], None] | None = None,
    ) -> None:
        """Write one unit row per store image (store order) into ``out`` ([N, K * D]).

        Args:
            store: a FeatureStore.
            out: float32 array-like [N, K * D] (e.g. a Zarr array).
            progress: called as ``progress(done, total)``.
        """
        from merg3r_flow.descriptors.driver import fit_sample_indices

        o = self.options
        ids = store.image_ids.tolist()
        expected = (len(ids), self.dimension(store.attrs.descriptor_dim))
        if tuple(out.shape) != expected:
            raise ValueError(f"local-vlad: out has shape {tuple(out.shape)}, expected {expected}")
        rng = np.random.default_rng(o.seed)
        chunks = []
        for row in fit_sample_indices(len(ids), o.fit_images):
            d = store.descriptors(ids[row])
            if len(d) > o.fit_descriptors_per_image:
                d = d[np.sort(rng.choice(len(d), o.fit_descriptors_per_image, replace=False))]
            chunks.append(np.asarray(d, np.float32))
        samples = np.concatenate(chunks) if chunks else np.zeros((0, 1), np.float32)
        if len(samples) < o.clusters:
            raise ConfigError(
                f"embed: only {len(samples)} local features to learn the {o.clusters} codewords "
                "of local-vlad; lower embed.descriptor_options.clusters, pass "
                f"{option_hint('embed', 'max_keypoints', 8192)}, or "
                f"{option_hint('embed', 'descriptor', 'histogram')}"
            )
        codebook = kmeans(samples, o.clusters, o.kmeans_iterations, o.seed)
        # rows are written a block at a time: one Zarr write costs about 20 ms whatever its
        # size (0.3 s of a 16-image scene's embed when written row by row)
        block = max(1, min(len(ids), int(getattr(out, "chunks", (256,))[0])))
        rows = np.zeros((block, expected[1]), np.float32)
        for start in range(0, len(ids), block):
            stop = min(start + block, len(ids))
            for row in range(start, stop):
                descriptors = np.asarray(store.descriptors(ids[row]), np.float32)
                rows[row - start] = vlad(descriptors, codebook)
                if progress is not None:
                    progress(row + 1, len(ids))
            out[start:stop] = rows[: stop - start]
