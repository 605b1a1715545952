"""Per image, the depth of its primary subset's prediction, world-scaled, read frame by frame.

Used by ``match`` (verification by lifting and reprojection), ``track`` (depth of the tracks)
and ``export`` (the dense cloud): depth maps are read one frame at a time from the subsets'
``infer-subset/subset_KKKK/prediction.zarr`` (chunked per frame) through an LRU cache, so memory
is bounded by ``cache`` frames whatever N.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.features.store import LRU
from merg3r_flow.results import AlignedImages


class DepthSource:
    """Per image, the depth (and confidence) of its primary subset's prediction, world-scaled.

    Depth maps are read one frame at a time from the subsets' ``prediction.zarr`` (chunked per
    frame) through an LRU cache.
    """

    def __init__(
        self, infer_dir: Path, align_dir: Path, images: AlignedImages, cache: int = 64
    ) -> None:
        from merg3r_flow.artifacts import artifact_path, unit_dirs
        from merg3r_flow.schemas.artifacts import AlignedSubsetRow, SubsetPredictionGroup
        from merg3r_flow.store import open_zarr, read_table

        subsets_path = artifact_path(align_dir, "align", "subsets")
        subsets = read_table(subsets_path, AlignedSubsetRow).to_pylist()
        self.scale = {r["subset_id"]: r["scale"] for r in subsets if r["aligned"]}
        self.groups: dict[int, Any] = {}
        self.frame: dict[int, dict[int, int]] = {}
        self.pred_from_orig: dict[int, np.ndarray] = {}  # [T, 2, 3] per subset, read once
        for unit_dir in unit_dirs(infer_dir, "infer-subset"):
            prediction = artifact_path(unit_dir, "infer-subset", "prediction")
            group, attrs = open_zarr(prediction, SubsetPredictionGroup)
            self.groups[attrs.subset_id] = group
            ids = np.asarray(group["image_ids"][:], np.int64)
            self.frame[attrs.subset_id] = {int(i): t for t, i in enumerate(ids)}
            self.pred_from_orig[attrs.subset_id] = np.asarray(
                group["pred_from_orig"][:], np.float64
            )
        self.primary = {
            int(i): int(s) for i, s in zip(images.image_ids, images.primary_subset, strict=True)
        }
        self._cache: LRU[Any] = LRU(self._load, cache)

    def _load(self, image_id: int) -> Any:
        from merg3r_flow.matching.verify import DepthView

        s = self.primary.get(image_id)
        if s is None or s not in self.groups or s not in self.scale:
            return None
        t = self.frame[s].get(image_id)
        if t is None:
            return None
        group = self.groups[s]
        depth = np.asarray(group["depth"][t], np.float32)
        if not (depth > 0).any():
            return None  # a sparse-depth backend without depth here: epipolar verification
        return DepthView(
            depth=depth,
            pred_from_orig=self.pred_from_orig[s][t],
            depth_scale=float(self.scale[s]),
            confidence=np.asarray(group["confidence"][t], np.float32),
        )

    def view(self, image_id: int) -> Any:
        """The :class:`~merg3r_flow.matching.verify.DepthView` of an image, or None."""
        return self._cache[int(image_id)]
