"""Tiny in-memory synthetic views with exact cameras and depth for the matching tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from merg3r_flow.synth.dataset import cached_scene
from merg3r_flow.synth.options import SynthOptions
from merg3r_flow.synth.render import render_view
from merg3r_flow.synth.trajectories import make_trajectory


@dataclass(frozen=True)
class Views:
    """images [N, H, W, 3] uint8, depth [N, H, W] float32 (m), cams [N, 3, 4], K [3, 3]."""

    images: np.ndarray
    depth: np.ndarray
    cams: np.ndarray
    K: np.ndarray


def render_views(
    frames: list[int], total: int = 40, width: int = 160, height: int = 120, seed: int = 0
) -> Views:
    """Frames ``frames`` of a ``total``-frame orbit of the room scene."""
    options = SynthOptions(width=width, height=height, num_frames=max(total, 10))
    scene = cached_scene("room", seed, 256)
    cams = make_trajectory(scene, "orbit", total, np.random.default_rng(seed))[frames]
    K = options.intrinsics()
    out = [render_view(scene, c, K, width, height) for c in cams]
    return Views(
        np.stack([o[0] for o in out]), np.stack([o[1] for o in out]), cams.astype(np.float64), K
    )


def true_error(xy0: np.ndarray, xy1: np.ndarray, views: Views, a: int, b: int) -> np.ndarray:
    """[M] distance between x1 and the GT reprojection of x0 (inf where x0 has no depth)."""
    from merg3r_flow.matching.verify import DepthView, lift, project, sample_depth

    view = DepthView(views.depth[a], np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    z = sample_depth(view, xy0, "bilinear")
    X = lift(xy0, z, views.cams[a], views.K)
    uv, zz = project(X, views.cams[b], views.K)
    err = np.linalg.norm(uv - xy1, axis=1)
    return np.where((z > 0) & (zz > 0) & np.isfinite(err), err, np.inf)
