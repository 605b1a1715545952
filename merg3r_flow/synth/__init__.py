"""Synthetic textured scenes with exact ground truth (``merg3r synth``).

``generate(SynthOptions(...), out_dir)`` ray-casts a scene (room, turntable, house or facade)
along a trajectory (orbit, walk or random views) into a dataset folder with images, a COLMAP
ground-truth model, z-depth maps and a reference point cloud; see ``dataset`` for the layout.

The names are imported on first use (PEP 562), so that a command which only needs the option
types (every ``merg3r`` process builds the ``synth`` command's options) does not import the
renderer.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from merg3r_flow.synth.dataset import generate
    from merg3r_flow.synth.options import SynthOptions, SynthSummary, make_options

__all__ = ["SynthOptions", "SynthSummary", "generate", "make_options"]

_HOME = {
    "generate": "merg3r_flow.synth.dataset",
    "SynthOptions": "merg3r_flow.synth.options",
    "SynthSummary": "merg3r_flow.synth.options",
    "make_options": "merg3r_flow.synth.options",
}


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOME[name]), name)
    globals()[name] = value
    return value
