"""``vggt``: VGGT (facebookresearch/vggt) as a geometry backend.

Install the model package and its weights (neither is on PyPI; weights are never downloaded by
merg3r-flow)::

    pip install git+https://github.com/facebookresearch/vggt
    hf download facebook/VGGT-1B model.safetensors      # into the Hugging Face cache, or
    # download https://huggingface.co/facebook/VGGT-1B/resolve/main/model.safetensors and set
    # the backend option weights=/path/to/model.safetensors (or its folder)

What ``predict`` does:

1. Loads the subset's images and preprocesses them as VGGT's ``load_and_preprocess_images``
   does (``mode`` "crop": width 518, height rounded to a multiple of 14 and centre-cropped to
   518; "pad": longest side 518, padded with white to a 518 square; bicubic resampling; frames
   of unequal size centred on the largest canvas). ``pred_from_orig`` is the exact affine map.
2. Runs the model once on the whole subset (no gradients; bfloat16 autocast on
   CUDA of compute capability >= 8.0, float16 on older GPUs, float32 on
   the CPU).
3. Converts its outputs (:mod:`merg3r_flow.backends.convert`): ``pose_enc`` (absolute
   translation, xyzw quaternion, fields of view) -> ``cam_from_world`` (VGGT's extrinsics are
   already camera-from-world, OpenCV) and K at the prediction size; ``depth`` is z-depth;
   ``depth_conf`` (``1 + exp(x) >= 1``) -> confidence ``depth_conf - 1`` (> 0). Padding pixels
   and pixels at or below ``min_confidence`` get depth 0 and confidence 0. Frames with
   non-finite outputs are marked unregistered.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.backends import convert
from merg3r_flow.backends import neural_common as nc
from merg3r_flow.backends.base import SubsetInput, SubsetPrediction
from merg3r_flow.errors import ConfigError

INSTALL_HINT = "git+https://github.com/facebookresearch/vggt"
"""``pip install`` argument of the official package."""

VGGT_UNUSED_HEADS = ("point_head", "track_head")
"""Heads of the released VGGT-1B checkpoint that are not built (the contract reads the camera
and depth heads only)."""


class Options(BaseModel):
    """Options of the ``vggt`` backend."""

    model_config = ConfigDict(extra="forbid")

    weights: Path | None = Field(
        default=None,
        description="weights file (.safetensors preferred; .pt/.pth as a plain state dict) or "
        "a folder holding model.safetensors; None: hub_repo from the Hugging Face cache",
    )
    hub_repo: str = Field(
        default="facebook/VGGT-1B",
        description="Hugging Face repository looked up in the local cache when weights is None",
    )
    cache_dir: Path | None = Field(
        default=None, description="Hugging Face cache folder (default: HF_HUB_CACHE)"
    )
    mode: Literal["crop", "pad"] = Field(
        default="crop",
        description="VGGT preprocessing: 'crop' (width image_size, height centre-cropped) or "
        "'pad' (longest side image_size, padded to a square; keeps every pixel)",
    )
    image_size: int = Field(
        default=convert.VGGT_IMAGE_SIZE,
        ge=convert.PATCH_SIZE,
        description="input width ('crop') or longest side ('pad') in pixels; a multiple of 14 "
        "(the model was trained at 518)",
    )
    principal_point: Literal["vggt", "centre"] = Field(
        default="vggt",
        description="principal point of the decoded intrinsics: VGGT's (W/2, H/2) or the OpenCV "
        "image centre ((W-1)/2, (H-1)/2)",
    )
    min_confidence: float = Field(
        default=0.0,
        ge=0.0,
        description="pixels whose confidence (depth_conf - 1) is at or below this get no "
        "estimate (depth and confidence 0)",
    )
    precision: nc.Precision = Field(
        default="auto",
        description="'auto' (bfloat16 autocast on CUDA compute capability >= 8.0, float16 on "
        "older GPUs, float32 on CPU), 'float32', 'bfloat16' or 'float16'",
    )


class Backend(nc.NeuralBackend):
    """VGGT geometry backend (see the module docstring).

    Args:
        options: the backend options.
        model: an already built model to use instead of the official package and weights (for
            tests and for callers holding a model): any callable taking images float32
            [1, T, 3, H, W] in [0, 1] and returning a dict with ``pose_enc`` [1, T, 9],
            ``depth`` [1, T, H, W, 1] and ``depth_conf`` [1, T, H, W] tensors, like
            ``vggt.models.vggt.VGGT``.
    """

    name = "vggt"
    package = "vggt"
    resample = "bicubic"
    output_keys = ("pose_enc", "depth", "depth_conf")
    fill = 1.0  # VGGT pads with white

    def __init__(self, options: Options | None = None, model: Any | None = None) -> None:
        super().__init__(options or Options(), model)
        if self.options.image_size % convert.PATCH_SIZE:
            raise ConfigError(
                f"vggt option image_size={self.options.image_size} must be a multiple of "
                f"{convert.PATCH_SIZE} (518 is what the model was trained at)"
            )

    def build_model(self) -> Any:
        """The official ``vggt.models.vggt.VGGT`` (without weights), built without the point
        and track heads that the contract does not read (no memory for their weights, no
        dense point head pass over every frame), where the installed version allows it."""
        module = nc.import_optional("vggt.models.vggt", self.name, INSTALL_HINT)
        try:
            model = module.VGGT(enable_point=False, enable_track=False)
        except TypeError:  # a version before the enable_* switches: the full network
            self.unexpected_weight_modules = ()
            return module.VGGT()
        self.unexpected_weight_modules = VGGT_UNUSED_HEADS
        return model

    def layouts(self, subset: SubsetInput) -> list[convert.FrameLayout]:
        """Each frame's preprocessing geometry (centred on a common canvas)."""
        o = self.options
        return convert.batch_layouts(
            [
                convert.vggt_frame_layout(int(w), int(h), o.mode, o.image_size)
                for w, h in np.asarray(subset.sizes)
            ]
        )

    def convert_outputs(
        self, out: dict[str, Any], layouts: list[convert.FrameLayout], version: str
    ) -> SubsetPrediction:
        """The contract prediction from VGGT's outputs (numpy, batch axis first) of frames
        preprocessed with ``layouts``."""
        t = len(layouts)
        W, H = layouts[0].canvas_size
        for key, shape in (("pose_enc", (1, t, 9)), ("depth_conf", (1, t, H, W))):
            if key not in out or tuple(np.shape(out[key])) != shape:
                raise ValueError(f"vggt output {key!r} must have shape {shape}")
        depth = np.asarray(out.get("depth"))
        if depth.shape not in ((1, t, H, W, 1), (1, t, H, W)):
            raise ValueError(f"vggt output 'depth' must have shape {(1, t, H, W, 1)}")
        cam_from_world, K = convert.vggt_pose_encoding_to_cameras(
            out["pose_enc"][0], (H, W), self.options.principal_point
        )
        pred_from_orig = np.stack([la.pred_from_orig for la in layouts])
        valid = np.stack(
            [convert.content_mask((H, W), la.pred_from_orig, la.orig_size) for la in layouts]
        )
        P, Kc, d, c, registered = convert.finalize_frames(
            cam_from_world,
            K,
            depth.reshape(t, H, W),
            convert.vggt_confidence(out["depth_conf"][0]),
            valid,
            self.options.min_confidence,
        )
        info = self.run_info((W, H), mode=self.options.mode, hub_repo=self.hub_repo)
        return SubsetPrediction(
            cam_from_world=P,
            K=Kc,
            pred_from_orig=pred_from_orig,
            depth=d,
            confidence=c,
            registered=registered,
            model=self.name,
            version=version,
            weights_hash=self._weights_hash,
            info=info,
        )
