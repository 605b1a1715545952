"""``dinov2``: DINOv2 global descriptors (the paper's image similarity), via HF transformers.

The descriptor is the mean of the last layer's patch tokens (``pooling="mean_patch"``, the
official code's choice) or the CLS token, L2-normalised. Images are resized to
``image_size x image_size`` (a multiple of the patch size, aspect ignored, so the whole view is
kept) and normalised with the ImageNet mean and standard deviation.

Weights are never downloaded: ``weights`` is a local folder holding ``config.json`` and
``model.safetensors`` (what ``save_pretrained`` writes), or a hub id already present in the
Hugging Face cache. Only safetensors files are loaded (never pickles).
``transformers`` is an optional dependency (extra ``dinov2``), imported when the backend is made.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.descriptors.base import l2_normalize, resolve_device
from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.imageio import resize_to

_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
_STD = np.array([0.229, 0.224, 0.225], np.float32)


class Dinov2Options(BaseModel):
    """Options of the ``dinov2`` backend.

    Attributes:
        weights: local model folder, or a hub id (e.g. "facebook/dinov2-base") in the HF cache.
        image_size: square input side in pixels; must be a multiple of the model's patch size.
        pooling: "mean_patch" (mean of patch tokens) or "cls".
        batch_size: images per forward pass.
        device: torch device ("cpu", "cuda", "auto").
        half: run in float16 (CUDA only).
    """

    model_config = ConfigDict(extra="forbid")

    weights: str = "facebook/dinov2-base"
    image_size: int = Field(default=224, ge=14)
    pooling: Literal["mean_patch", "cls"] = "mean_patch"
    batch_size: int = Field(default=16, ge=1)
    device: str = "cpu"
    half: bool = False


_HOW_TO_GET = (
    "download it once on a machine with network, e.g. "
    "`huggingface-cli download facebook/dinov2-base --local-dir DIR`, then pass weights=DIR "
    "(a folder with config.json and model.safetensors)"
)


def load_dinov2(weights: str, device: str = "cpu"):  # -> transformers.Dinov2Model
    """Load a Dinov2Model from a local folder or the HF cache, never from the network.

    Raises:
        ConfigError: transformers is not installed.
        InputError: the weights are absent or not in safetensors format.
    """
    try:
        from transformers import Dinov2Model
    except ImportError as exc:
        raise ConfigError(
            "descriptor backend 'dinov2' needs the optional dependency transformers: "
            "pip install 'merg3r-flow[dinov2]' (or pip install transformers safetensors)"
        ) from exc
    path = Path(weights).expanduser()
    looks_local = path.exists() or weights.startswith((".", "/", "~")) or weights.count("/") > 1
    if looks_local:
        if not (path / "config.json").is_file():
            raise InputError(f"dinov2 weights folder {path} has no config.json; {_HOW_TO_GET}")
        if not any(path.glob("*.safetensors")):
            raise InputError(
                f"dinov2 weights folder {path} has no .safetensors file (pickled checkpoints "
                f"are refused); {_HOW_TO_GET}"
            )
        source = str(path)
    else:
        source = weights
    try:
        model = Dinov2Model.from_pretrained(source, local_files_only=True, use_safetensors=True)
    except (OSError, ValueError) as exc:
        raise InputError(
            f"dinov2 weights {weights!r} are not available offline (not a local folder, not in "
            f"the Hugging Face cache); {_HOW_TO_GET}"
        ) from exc
    return model.eval().to(device)


class Dinov2Backend:
    """``dinov2`` backend (see module doc); also provides patch tokens for re-scoring."""

    name = "dinov2"
    needs_fit = False

    def __init__(self, options: Dinov2Options | None = None) -> None:
        self.options = options or Dinov2Options()
        o = self.options
        self.device = resolve_device(o.device)
        if o.half and not self.device.startswith("cuda"):
            raise ConfigError("dinov2 half=True needs a CUDA device; set half=False")
        self.model = load_dinov2(o.weights, self.device)
        if o.half:
            self.model = self.model.half()
        patch = int(self.model.config.patch_size)
        if o.image_size % patch:
            raise ConfigError(
                f"dinov2 image_size={o.image_size} must be a multiple of the patch size {patch}"
            )
        self.dimension = int(self.model.config.hidden_size)
        self.batch_size = o.batch_size
        self.max_side: int | None = max(4 * o.image_size, 1024)

    def fit(self, images: Sequence[np.ndarray]) -> None:
        """No statistics needed."""

    def _forward(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Last hidden state float32 [B, 1 + P, C] for RGB uint8 images."""
        import torch

        s = self.options.image_size
        batch = np.stack([resize_to(im, (s, s)) for im in images]).astype(np.float32) / 255.0
        batch = (batch - _MEAN) / _STD
        t = torch.from_numpy(batch).permute(0, 3, 1, 2).contiguous().to(self.device)
        if self.options.half:
            t = t.half()
        with torch.inference_mode():
            out = self.model(pixel_values=t).last_hidden_state
        return out.float().cpu().numpy()

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """float32 [B, hidden_size] unit rows."""
        if len(images) == 0:
            return np.zeros((0, self.dimension), np.float32)
        h = self._forward(images)
        g = h[:, 1:].mean(1) if self.options.pooling == "mean_patch" else h[:, 0]
        return l2_normalize(g)

    def tokens(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Unit-norm patch tokens float32 [B, P, C] (P = (image_size / patch)^2)."""
        if len(images) == 0:
            p = (self.options.image_size // int(self.model.config.patch_size)) ** 2
            return np.zeros((0, p, self.dimension), np.float32)
        return l2_normalize(self._forward(images)[:, 1:], axis=-1)
