"""Per track observation: its pixel, world depth, depth confidence and colour.

The ``track`` stage's observations (:class:`~merg3r_flow.tracks.unionfind.TrackGraph`, sorted
by (image, keypoint)) are read one image at a time: the keypoints from ``embed``'s feature
store, the depth and confidence of the image's primary subset sampled at them (world units:
subset depth times the subset's Sim(3) scale; 0 where the image has no depth), and the RGB of
the original image when colours are wanted.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:
    from merg3r_flow.features.store import FeatureStore
    from merg3r_flow.matching.depth_source import DepthSource
    from merg3r_flow.tracks.unionfind import TrackGraph


def sample_observations(
    graph: TrackGraph,
    feats: FeatureStore,
    depth: DepthSource,
    interpolation: Literal["nearest", "bilinear"],
    paths: Mapping[int, Path] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xy [O, 2] original pixels, z [O] world depth, conf [O], rgb [O, 3] uint8) per
    observation of ``graph``; ``rgb`` stays 0 when ``paths`` (image id -> file) is None."""
    from merg3r_flow.imageio import load_rgb
    from merg3r_flow.matching.verify import sample_grid
    from merg3r_flow.progress import progress_bar
    from merg3r_flow.tracks.positions import sample_colours

    n_obs = graph.track.size
    xy = np.zeros((n_obs, 2), np.float64)
    z = np.zeros(n_obs, np.float64)
    conf = np.zeros(n_obs, np.float64)
    rgb = np.zeros((n_obs, 3), np.uint8)
    # observations are sorted by (image, keypoint): one contiguous block per image
    starts = np.flatnonzero(np.r_[True, graph.image[1:] != graph.image[:-1]]) if n_obs else []
    bounds = np.r_[starts, n_obs].astype(np.int64)
    with progress_bar("observations", len(starts)) as update:
        spans = zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)
        for done, (lo, hi) in enumerate(spans):
            image_id = int(graph.image[lo])
            pts = feats.keypoints(image_id)[graph.keypoint[lo:hi]].astype(np.float64)
            xy[lo:hi] = pts
            view = depth.view(image_id)
            if view is not None:
                d = sample_grid(view.depth, view.pred_from_orig, pts, interpolation)
                z[lo:hi] = d * float(view.depth_scale)
                if view.confidence is not None:
                    conf[lo:hi] = sample_grid(
                        view.confidence, view.pred_from_orig, pts, interpolation
                    )
            if paths is not None:
                rgb[lo:hi] = sample_colours(load_rgb(paths[image_id]), pts)
            update(done + 1, len(starts))
    return xy, z, conf, rgb
