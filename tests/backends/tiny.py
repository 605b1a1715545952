"""Helpers of the whole-network backend tests."""

from __future__ import annotations

from pathlib import Path

from merg3r_flow.cli.app import build_app, run_cli


def cli(*argv: object) -> int:
    """``merg3r ARGV`` in this process; its exit code."""
    return run_cli(build_app(), [str(a) for a in argv])


def tiny_subset(folder: Path, t: int) -> object:
    """A SubsetInput of ``t`` random 64x48 images written into ``folder``."""
    import numpy as np
    from PIL import Image

    from merg3r_flow.backends.base import SubsetInput

    rng = np.random.default_rng(0)
    paths = []
    for i in range(t):
        p = folder / f"{i}.png"
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(p)
        paths.append(p)
    return SubsetInput(
        subset_id=0, image_ids=np.arange(t), paths=tuple(paths), sizes=np.array([[64, 48]] * t),
        names=tuple(p.name for p in paths), dataset_root=folder,
    )  # fmt: skip
