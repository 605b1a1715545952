"""The motion between pseudo-video neighbours and the stride chosen from it
(:mod:`merg3r_flow.partitioning.density`), on features with a known displacement."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.features.base import Features
from merg3r_flow.partitioning.density import (
    MAX_STRIDE,
    MIN_MATCHES,
    TARGET_MOTION,
    auto_stride,
    pair_motion,
    step_motion,
)

SIZE = (640, 480)  # diagonal 800 px


def _descriptors(n: int, seed: int) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, 128)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _view(points: np.ndarray, descriptors: np.ndarray, shift: np.ndarray) -> Features:
    return Features(
        (points + shift).astype(np.float32), descriptors, np.ones(len(points), np.float32), SIZE
    )


def test_pair_motion_is_the_median_displacement_over_the_diagonal() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 400, size=(300, 2))
    desc = _descriptors(300, 1)
    f0 = _view(points, desc, np.zeros(2))
    noisy = desc + 0.01 * _descriptors(300, 2)
    f1 = _view(points, noisy, np.array([24.0, 0.0]))
    motion, n = pair_motion(f0, f1)
    assert n == 300
    assert motion == pytest.approx(24.0 / 800.0, rel=1e-5)


def test_a_pair_without_enough_matches_is_a_long_step() -> None:
    points = np.random.default_rng(0).uniform(0, 400, size=(200, 2))
    f0 = _view(points, _descriptors(200, 1), np.zeros(2))
    f1 = _view(points, _descriptors(200, 7), np.zeros(2))  # another place
    motion, n = pair_motion(f0, f1)
    assert motion == float("inf") and n < MIN_MATCHES


def _video(n: int, step_px: float, jumps: tuple[int, ...] = ()) -> dict[int, Features]:
    """n frames of one drifting view (every frame ``step_px`` further right), image ids 100 +
    position; at each of ``jumps`` the view changes to an unrelated place."""
    rng = np.random.default_rng(3)
    points = rng.uniform(0, 300, size=(250, 2))
    desc, out = _descriptors(250, 4), {}
    for k in range(n):
        if k in jumps:
            desc = _descriptors(250, 10 + k)
        out[100 + k] = _view(points, desc, np.array([k * step_px, 0.0]))
    return out


def test_step_motion_grows_with_the_path_distance_and_ignores_jumps() -> None:
    frames = _video(60, 4.0, jumps=(30,))
    path = np.arange(100, 160)
    one = step_motion(path, frames.__getitem__, skip=1, samples=20)
    assert one.median == pytest.approx(4.0 / 800.0, rel=1e-5)
    two = step_motion(path, frames.__getitem__, skip=2, samples=20)
    assert two.median == pytest.approx(8.0 / 800.0, rel=1e-5)
    # every pair across the jump at 30 is unmatched; with all positions sampled exactly one is
    every = step_motion(path, frames.__getitem__, skip=1, samples=100)
    assert every.pairs == 59 and every.unmatched == 1
    assert step_motion(path[:1], frames.__getitem__).pairs == 0


@pytest.mark.parametrize(
    ("motion", "stride"),
    [
        (float("inf"), 1),
        (2 * TARGET_MOTION, 1),
        (TARGET_MOTION, 1),
        (TARGET_MOTION / 2, 2),
        (TARGET_MOTION / 2.5, 2),
        (TARGET_MOTION / 3, 3),
        (TARGET_MOTION / 100, MAX_STRIDE),
        (0.0, MAX_STRIDE),
    ],
)
def test_auto_stride_takes_as_many_steps_as_fit_the_target(motion: float, stride: int) -> None:
    assert auto_stride(motion) == stride


def test_a_denser_video_gets_a_larger_stride() -> None:
    """The same drift sampled twice as densely halves the motion per step; the stride that
    follows takes about the same stretch per subset step."""
    sparse = _video(40, 0.9 * TARGET_MOTION * 800)
    dense = _video(80, 0.45 * TARGET_MOTION * 800)
    s1 = auto_stride(step_motion(np.arange(100, 140), sparse.__getitem__).median)
    s2 = auto_stride(step_motion(np.arange(100, 180), dense.__getitem__).median)
    assert (s1, s2) == (1, 2)
