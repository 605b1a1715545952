"""Synthetic textured scenes with exact ground truth (``merg3r synth``).

``generate(SynthOptions(...), out_dir)`` ray-casts a scene (room, turntable, house or facade)
along a trajectory (orbit, walk or random views) into a dataset folder with images, a COLMAP
ground-truth model, z-depth maps and a reference point cloud; see ``dataset`` for the layout.
"""

from __future__ import annotations

from merg3r_flow.synth.dataset import generate
from merg3r_flow.synth.options import SynthOptions, SynthSummary, make_options

__all__ = ["SynthOptions", "SynthSummary", "generate", "make_options"]
