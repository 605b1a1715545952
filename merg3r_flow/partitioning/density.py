"""How far the view moves between neighbours of the pseudo-video, and the stride it calls for.

A classical subset backend needs baseline inside each subset: where frames are dense (a video, a
slow walk), a contiguous subset of T frames is a short stretch of the scene and its incremental
mapping splits (BENCHMARKS.md, "N = 2,000"), while a subset of every second frame of twice the
stretch maps whole. :func:`step_motion` measures the density from the local features that
``embed`` extracted: on a sample of path positions i, the features of ``path[i]`` and
``path[i + 1]`` are matched (mutual nearest neighbours with the ratio test) and the median
image displacement of the matches is taken, as a fraction of the image diagonal; the median
over the sample is the motion of one step. A pair with too few matches (a jump of the
pseudo-video, a new place) counts as a long step. :func:`auto_stride` turns it into the stride
of :func:`~merg3r_flow.partitioning.sliding.sliding_members`: the largest s with s steps still
at most :data:`TARGET_MOTION`, so that a subset's neighbours move about as far as contiguous
neighbours do where contiguous subsets map well.

The displacement mixes rotation and parallax; it is a proxy for the baseline, calibrated on
the rendered walk-through (``house``, 640x480): one step moves 0.0087 of the diagonal at 2,000
frames (where contiguous subsets split and stride 2 maps every subset whole) and 0.0167 at
1,000 (frames two apart at 2,000; contiguous subsets map whole there), so the target of 0.022
gives stride 2 at 2,000 frames and 1 at 1,000 (the change to 2 at about 1,600, to 3 at about
2,400 frames). Strides above 2 have not been run end to end (BENCHMARKS.md, "Choosing the
stride by the frame density").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from merg3r_flow.features.base import Features

#: the step (median displacement, fraction of the image diagonal) that a subset's consecutive
#: frames should reach; see the module docstring and BENCHMARKS.md
TARGET_MOTION = 0.022
#: the largest stride :func:`auto_stride` chooses
MAX_STRIDE = 4
#: path positions sampled by :func:`step_motion`
SAMPLES = 48
#: fewest matches for a pair's displacement to count (fewer: a long step)
MIN_MATCHES = 20


@dataclass(frozen=True)
class StepMotion:
    """The measured motion of one step of the pseudo-video.

    Attributes:
        median: median over the sampled pairs of their median match displacement, as a
            fraction of the image diagonal (``inf`` when most pairs had too few matches).
        pairs: pairs sampled.
        unmatched: pairs with fewer than ``MIN_MATCHES`` matches (counted as ``inf``).
    """

    median: float
    pairs: int
    unmatched: int


def pair_motion(f0: Features, f1: Features, ratio: float = 0.8) -> tuple[float, int]:
    """Median displacement of the matches of two images (fraction of image 0's diagonal) and
    the number of matches; ``inf`` with fewer than ``MIN_MATCHES``."""
    from merg3r_flow.matching.matchers import mutual_nn_ratio

    m = mutual_nn_ratio(f0.descriptors, f1.descriptors, ratio=ratio)
    n = len(m.indices)
    if n < MIN_MATCHES:
        return float("inf"), n
    d = f1.keypoints[m.indices[:, 1]] - f0.keypoints[m.indices[:, 0]]
    diagonal = float(np.hypot(*f0.image_size))
    return float(np.median(np.linalg.norm(d, axis=1)) / diagonal), n


def step_motion(
    path: np.ndarray,
    features: Callable[[int], Features],
    skip: int = 1,
    samples: int = SAMPLES,
) -> StepMotion:
    """The motion between path neighbours ``skip`` apart (module docstring).

    Args:
        path: [N] image ids in pseudo-video order.
        features: image id -> its local features (e.g. ``FeatureStore.features``).
        skip: path distance of the pairs (1: neighbours).
        samples: pairs sampled, evenly spaced along the path (all of them when fewer exist).
    """
    path = np.asarray(path, np.int64)
    n = path.size - skip
    if n <= 0:
        return StepMotion(float("inf"), 0, 0)
    at = np.unique(np.linspace(0, n - 1, min(samples, n)).round().astype(np.int64))
    values = np.array([pair_motion(features(int(path[i])), features(int(path[i + skip])))[0]
                       for i in at])  # fmt: skip
    return StepMotion(float(np.median(values)), int(at.size), int(np.isinf(values).sum()))


def auto_stride(motion: float, target: float | None = None, max_stride: int = MAX_STRIDE) -> int:
    """The largest stride s <= ``max_stride`` with ``s * motion <= target`` (at least 1;
    ``target`` None: :data:`TARGET_MOTION`)."""
    target = TARGET_MOTION if target is None else target
    if not np.isfinite(motion):
        return 1
    if motion <= 0:
        return max_stride
    return int(np.clip(np.floor(target / motion), 1, max_stride))
