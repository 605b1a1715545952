"""A test-only geometry backend: exact, simple predictions with injectable faults."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.backends.base import SubsetInput, SubsetPrediction, resize_crop_affine


class Options(BaseModel):
    model_config = ConfigDict(extra="forbid")
    nan_frames: list[int] = Field(default_factory=list, description="positions given NaN poses")
    fail: bool = Field(False, description="raise in predict")
    scale: float = Field(0.5, description="prediction resolution / original")


class Backend:
    name = "fake"

    def __init__(self, options: Options) -> None:
        self.options = options

    def predict(self, subset: SubsetInput, device: str | None = None) -> SubsetPrediction:
        if self.options.fail:
            raise RuntimeError("fake backend failure")
        t = len(subset)
        s = self.options.scale
        w, h = (round(float(v) * s) for v in subset.sizes[0])
        cam = np.tile(np.hstack([np.eye(3), np.zeros((3, 1))]), (t, 1, 1))
        cam[:, 0, 3] = np.arange(t)
        K = np.tile(
            np.array([[50.0 * s, 0, (w - 1) / 2], [0, 50.0 * s, (h - 1) / 2], [0, 0, 1]]), (t, 1, 1)
        )
        depth = np.ones((t, h, w), np.float32)
        for i in self.options.nan_frames:
            cam[i] = np.nan
            depth[i] = np.inf
        return SubsetPrediction(
            cam_from_world=cam,
            K=K,
            pred_from_orig=np.tile(resize_crop_affine(s, s), (t, 1, 1)),
            depth=depth,
            confidence=np.ones((t, h, w), np.float32),
            registered=np.ones(t, bool),
            model="fake",
            version="1",
            info={
                "scratch_dir": str(subset.scratch_dir),
                "scratch_exists": int(
                    subset.scratch_dir is not None and subset.scratch_dir.is_dir()
                ),
            },
        )
