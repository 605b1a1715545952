"""``pi3``: Pi3 / Pi3X (yyfz/Pi3) as a geometry backend.

Install the model package and its weights (neither is on PyPI; weights are never downloaded by
merg3r-flow)::

    pip install git+https://github.com/yyfz/Pi3   # or: git clone it, pip install -e ./Pi3
    hf download yyfz233/Pi3X model.safetensors      # into the Hugging Face cache, or
    # download https://huggingface.co/yyfz233/Pi3X/resolve/main/model.safetensors (or
    # yyfz233/Pi3 for variant="pi3") and set the backend option weights=/path/to/file

What ``predict`` does:

1. Loads the subset's images and resizes them as Pi3's loader does: the first image fixes one
   size for the whole batch (aspect kept, at most ``pixel_limit`` pixels, both sides multiples
   of 14), every image is resized to it (Lanczos), nothing is cropped or padded. Each frame's
   ``pred_from_orig`` is its exact resize.
2. Runs the model once on the subset (no gradients; bfloat16 autocast on
   CUDA of compute capability >= 8.0, float16 on older GPUs, float32 on the
   CPU). Pi3X is built without its multimodal (conditioning) branch.
3. Converts its outputs (:mod:`merg3r_flow.backends.convert`): ``camera_poses`` are
   camera-to-world (OpenCV) 4x4 and are inverted to ``cam_from_world``; intrinsics are
   recovered from ``local_points`` (camera-frame points per pixel) by weighted least squares
   (weights = confidence; principal point at the image centre unless
   ``estimate_principal_point``); depth is the local z; confidence is ``sigmoid(conf)`` in
   (0, 1). Pixels at or below ``min_confidence`` get depth 0 and confidence 0; frames with
   non-finite outputs or no usable pixel are marked unregistered.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.backends import convert
from merg3r_flow.backends import neural_common as nc
from merg3r_flow.backends.base import SubsetInput, SubsetPrediction

INSTALL_HINT = "git+https://github.com/yyfz/Pi3 (or clone it and pip install -e .)"
"""``pip install`` argument of the official package."""

HUB_REPOS: dict[str, str] = {"pi3x": "yyfz233/Pi3X", "pi3": "yyfz233/Pi3"}
"""Default Hugging Face repository of each variant."""

PI3X_MULTIMODAL = ("depth_emb", "depth_encoder", "pose_inject_blk", "ray_embed")
"""Modules of Pi3X's multimodal (conditioning) branch, in its checkpoint but not built here
(``Pi3X(use_multimodal=False)``; checked against upstream 9fa3ddb in the tests)."""


class Options(BaseModel):
    """Options of the ``pi3`` backend."""

    model_config = ConfigDict(extra="forbid")

    variant: Literal["pi3x", "pi3"] = Field(
        default="pi3x", description="'pi3x' (Pi3X, recommended upstream) or 'pi3' (original Pi3)"
    )
    weights: Path | None = Field(
        default=None,
        description="weights file (.safetensors preferred; .pt/.pth as a plain state dict) or "
        "a folder holding model.safetensors; None: hub_repo from the Hugging Face cache",
    )
    hub_repo: str | None = Field(
        default=None,
        description="Hugging Face repository looked up in the local cache when weights is None "
        "(default: yyfz233/Pi3X or yyfz233/Pi3 by variant)",
    )
    cache_dir: Path | None = Field(
        default=None, description="Hugging Face cache folder (default: HF_HUB_CACHE)"
    )
    pixel_limit: int = Field(
        default=convert.PI3_PIXEL_LIMIT,
        ge=convert.PATCH_SIZE**2,
        description="upper bound on width*height of the model input (Pi3's default 255000)",
    )
    estimate_principal_point: bool = Field(
        default=False,
        description="solve the principal point in the intrinsics fit (default: image centre, "
        "as Pi3 does)",
    )
    shared_focal: bool = Field(default=False, description="force fx = fy in the intrinsics fit")
    min_confidence: float = Field(
        default=0.0,
        ge=0.0,
        lt=1.0,
        description="pixels whose confidence sigmoid(conf) is at or below this get no estimate "
        "(Pi3's examples keep > 0.1)",
    )
    precision: nc.Precision = Field(
        default="auto",
        description="'auto' (bfloat16 autocast on CUDA compute capability >= 8.0, float16 on "
        "older GPUs, float32 on CPU), 'float32', 'bfloat16' or 'float16'",
    )


class Backend(nc.NeuralBackend):
    """Pi3 / Pi3X geometry backend (see the module docstring).

    Args:
        options: the backend options.
        model: an already built model to use instead of the official package and weights (for
            tests and for callers holding a model): any callable taking images float32
            [1, T, 3, H, W] in [0, 1] and returning a dict with ``camera_poses`` [1, T, 4, 4]
            (camera-to-world), ``local_points`` [1, T, H, W, 3] and ``conf`` [1, T, H, W, 1]
            (logits) tensors, like ``pi3.models.pi3x.Pi3X``.
    """

    name = "pi3"
    package = "pi3"
    resample = "lanczos"
    output_keys = ("camera_poses", "local_points", "conf")

    def __init__(self, options: Options | None = None, model: Any | None = None) -> None:
        super().__init__(options or Options(), model)
        if self.options.variant == "pi3x":  # its weights hold the multimodal branch, not built
            self.unexpected_weight_modules = PI3X_MULTIMODAL

    @property
    def hub_repo(self) -> str:
        """The hub repository looked up in the cache."""
        return self.options.hub_repo or HUB_REPOS[self.options.variant]

    def build_model(self) -> Any:
        """The official Pi3X (without its multimodal branch) or Pi3 (without weights)."""
        if self.options.variant == "pi3x":
            module = nc.import_optional("pi3.models.pi3x", self.name, INSTALL_HINT)
            return module.Pi3X(use_multimodal=False)
        return nc.import_optional("pi3.models.pi3", self.name, INSTALL_HINT).Pi3()

    def layouts(self, subset: SubsetInput) -> list[convert.FrameLayout]:
        """Each frame's preprocessing geometry (one size for the batch, from the first image)."""
        sizes = np.asarray(subset.sizes)
        target = convert.pi3_target_size(
            int(sizes[0, 0]), int(sizes[0, 1]), self.options.pixel_limit
        )
        return [convert.pi3_frame_layout(int(w), int(h), target) for w, h in sizes]

    def convert_outputs(
        self, out: dict[str, Any], layouts: list[convert.FrameLayout], version: str
    ) -> SubsetPrediction:
        """The contract prediction from Pi3's outputs (numpy, batch axis first) of frames
        preprocessed with ``layouts``."""
        o = self.options
        t = len(layouts)
        W, H = layouts[0].canvas_size
        expected = {
            "camera_poses": (1, t, 4, 4),
            "local_points": (1, t, H, W, 3),
            "conf": (1, t, H, W, 1),
        }
        for key, shape in expected.items():
            if key not in out or tuple(np.shape(out[key])) != shape:
                raise ValueError(f"pi3 output {key!r} must have shape {shape}")
        points = np.asarray(out["local_points"][0], np.float64)
        confidence = convert.pi3_confidence(out["conf"][0, ..., 0])
        weights = np.where(confidence > o.min_confidence, confidence, 0.0)
        K = convert.intrinsics_from_local_points(
            points,
            weights,
            estimate_principal_point=o.estimate_principal_point,
            shared_focal=o.shared_focal,
        )
        P, Kc, d, c, registered = convert.finalize_frames(
            convert.cam_from_world_from_cam_to_world(out["camera_poses"][0]),
            K,
            convert.depth_from_local_points(points),
            confidence,
            None,
            o.min_confidence,
        )
        info = self.run_info((W, H), variant=o.variant, hub_repo=self.hub_repo)
        return SubsetPrediction(
            cam_from_world=P,
            K=Kc,
            pred_from_orig=np.stack([la.pred_from_orig for la in layouts]),
            depth=d,
            confidence=c,
            registered=registered,
            model=f"{self.name}:{o.variant}",
            version=version,
            weights_hash=self._weights_hash,
            info=info,
        )
