"""The streaming driver: image files -> one global descriptor each, batch by batch.

Memory is bounded by one batch of decoded images plus the output ``[N, D]`` (which may itself be
an on-disk array such as a Zarr array passed as ``out``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.descriptors.base import DescriptorBackend
from merg3r_flow.errors import ConfigError
from merg3r_flow.imageio import load_rgb


def fit_sample_indices(n: int, sample: int) -> list[int]:
    """``min(n, sample)`` indices spread evenly over ``range(n)`` (deterministic)."""
    if n <= sample:
        return list(range(n))
    return sorted({int(i) for i in np.linspace(0, n - 1, sample).round()})


def compute_descriptors(
    paths: Sequence[Path | str],
    backend: DescriptorBackend,
    batch_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    fit_sample: int = 64,
    out: Any | None = None,
    background: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Global descriptors of image files, streamed in batches.

    Args:
        paths: N image files (order = row order of the result).
        backend: a descriptor backend; when ``backend.needs_fit`` it is first fitted on
            ``fit_sample`` images spread evenly over ``paths``.
        batch_size: images decoded per step (defaults to ``backend.batch_size``).
        progress: called as ``progress(done, total)`` after each batch.
        fit_sample: images used to fit backends that need collection statistics.
        out: optional preallocated ``[N, D]`` float32 array-like (e.g. a Zarr array) that rows
            are written into; a numpy array is allocated when None.
        background: colour transparent pixels are composited over.

    Returns:
        float32 ``[N, D]`` with unit L2 rows (``out`` itself when given).
    """
    bs = int(batch_size or backend.batch_size)
    if bs < 1:
        raise ConfigError(f"batch_size={batch_size} must be at least 1")
    n = len(paths)
    if out is None:
        out = np.zeros((n, backend.dimension), np.float32)
    elif tuple(out.shape) != (n, backend.dimension):
        raise ConfigError(f"out has shape {tuple(out.shape)}, expected {(n, backend.dimension)}")

    def load(p: Path | str) -> np.ndarray:
        return load_rgb(p, max_side=backend.max_side, background=background)

    if backend.needs_fit and n:
        picks = fit_sample_indices(n, fit_sample)
        backend.fit([load(paths[i]) for i in picks])
    for start in range(0, n, bs):
        images = [load(p) for p in paths[start : start + bs]]
        desc = np.asarray(backend.describe(images), np.float32)
        out[start : start + len(images)] = desc
        if progress is not None:
            progress(start + len(images), n)
    return out
