"""The global-descriptor backend protocol and small shared helpers.

A backend turns a batch of RGB uint8 images ``[H_i, W_i, 3]`` (sizes may differ within a batch)
into one L2-normalised float32 descriptor per image, ``[B, D]``. Cosine similarity between two
images is then the dot product of their descriptors.

Backends that need statistics of the collection (a codebook) set ``needs_fit = True``; the
streaming driver then calls ``fit`` once on a deterministic sample of the collection before
``describe``. Backends may offer a pair re-scoring hook (``rescore_pairs``), used on top-k
candidate pairs only (the DINO mutual-nearest-neighbour patch score).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class DescriptorBackend(Protocol):
    """What every global-descriptor backend provides.

    Attributes:
        name: registry name of the backend.
        dimension: descriptor length D.
        batch_size: images per ``describe`` call the driver should use by default.
        device: torch device string ("cpu", "cuda", ...); "cpu" for numpy-only backends.
        max_side: the driver may downscale images so that max(H, W) <= max_side before
            calling ``describe`` (saves decoding memory); None to pass full images.
        needs_fit: whether ``fit`` must be called before ``describe``.
    """

    name: str
    dimension: int
    batch_size: int
    device: str
    max_side: int | None
    needs_fit: bool

    def fit(self, images: Sequence[np.ndarray]) -> None:
        """Learn collection statistics from sample images ``[H, W, 3]`` uint8 (no-op if unused)."""
        ...

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Descriptors of RGB uint8 images ``[H_i, W_i, 3]``: float32 ``[B, D]``, unit L2 rows."""
        ...


@runtime_checkable
class PairRescorer(Protocol):
    """Optional hook: a finer similarity for candidate pairs, from per-image local tokens."""

    def tokens(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Per-image local tokens, float32 ``[B, P, C]`` with unit L2 rows."""
        ...


def l2_normalize(x: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """Divide by the L2 norm along ``axis`` (zero vectors stay zero); returns float32."""
    x = np.asarray(x, np.float32)
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return (x / np.maximum(n, eps)).astype(np.float32)


def signed_sqrt(x: np.ndarray) -> np.ndarray:
    """Power normalisation ``sign(x) * sqrt(|x|)`` (reduces burstiness of aggregated features)."""
    return (np.sign(x) * np.sqrt(np.abs(x))).astype(np.float32)


def cosine_similarity(a: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """``[N, M]`` cosine similarities of rows of ``a [N, D]`` and ``b [M, D]`` (b defaults to a)."""
    an = l2_normalize(a)
    bn = an if b is None else l2_normalize(b)
    return an @ bn.T


def resolve_device(device: str) -> str:
    """Validate a torch device string; "auto" picks "cuda" when available, else "cpu"."""
    from merg3r_flow.errors import ConfigError

    if device == "auto":
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu":
        return device
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"device={device!r} requested but CUDA is not available; use 'cpu'")
        return device
    if device == "mps":
        return device
    raise ConfigError(f"unknown device {device!r}: use 'cpu', 'cuda', 'cuda:N', 'mps' or 'auto'")
