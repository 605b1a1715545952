"""Ordering quality against ground truth on small synthetic scenes (embed engine + order).

Thresholds come from measurements (histogram backend, 96x72, texture 64) with margin: on
room/orbit with 40 frames the path's mean consecutive ground-truth step is 0.12-0.15x that of a
random order over seeds 0-3 (the true video order is 0.125x) and its median step equals the
true one; with 5 distractors from the facade scene all of them were flagged (seeds 0, 1, 3) or
put at an end of the path (seed 2), and no scene frame was flagged. benchmarks/
bench_ordering_quality.py measures the same quantities on larger scenes and every backend.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.catalog import CatalogOptions, catalog_input, resolve_record_path
from merg3r_flow.descriptors.driver import compute_descriptors
from merg3r_flow.descriptors.registry import create_backend
from merg3r_flow.io.reference import load_reference
from merg3r_flow.ordering.order import OrderOptions, order_images
from merg3r_flow.synth import SynthOptions, generate

SMALL = {"width": 96, "height": 72, "texture_size": 64, "cloud_points": 1000, "shuffle": True}


@dataclass(frozen=True)
class Ordered:
    """A synthetic dataset ordered by the pipeline engines."""

    path: list[str]
    outliers: set[str]
    centers: dict[str, np.ndarray]
    video_order: tuple[str, ...]
    distractors: frozenset[str]


def _order_dataset(root: Path) -> Ordered:
    ref = load_reference(root)
    scan = catalog_input(root / "images", options=CatalogOptions())
    usable = scan.usable()
    names = [r.relpath for r in usable]
    desc = compute_descriptors(
        [resolve_record_path(scan.root, r) for r in usable], create_backend("histogram")
    )
    result = order_images(np.asarray(desc), OrderOptions())
    c = ref.cameras.centers()
    assert ref.video_order is not None
    return Ordered(
        path=[names[i] for i in result.path],
        outliers={names[i] for i in result.outliers},
        centers={n: c[i] for i, n in enumerate(ref.cameras.names)},
        video_order=ref.video_order,
        distractors=frozenset(ref.distractors),
    )


def _steps(centers: dict[str, np.ndarray], names: list[str] | tuple[str, ...]) -> np.ndarray:
    c = np.stack([centers[n] for n in names])
    return np.linalg.norm(np.diff(c, axis=0), axis=1)


def _random_mean_step(centers: dict[str, np.ndarray], names: tuple[str, ...]) -> float:
    """Mean consecutive step of 20 seeded random orders of ``names``."""
    rng = np.random.default_rng(0)
    pool = list(names)
    orders = [[pool[i] for i in rng.permutation(len(pool))] for _ in range(20)]
    return float(np.mean([_steps(centers, order).mean() for order in orders]))


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Ordered:
    """room/orbit, 40 shuffled frames."""
    root = tmp_path_factory.mktemp("quality") / "room"
    generate(SynthOptions(scene="room", trajectory="orbit", num_frames=40, **SMALL), root)
    return _order_dataset(root)


@pytest.fixture(scope="module")
def room_with_distractors(tmp_path_factory: pytest.TempPathFactory) -> Ordered:
    """room/orbit, 40 shuffled frames plus 5 frames of the facade scene at random positions."""
    root = tmp_path_factory.mktemp("quality") / "room_d5"
    options = SynthOptions(scene="room", trajectory="orbit", num_frames=40, distractors=5, **SMALL)
    generate(options, root)
    return _order_dataset(root)


def test_pseudo_video_follows_the_trajectory(room: Ordered) -> None:
    scene_path = [n for n in room.path if n in room.centers]
    assert len(scene_path) >= 38  # at most 2 scene frames flagged
    path_step = _steps(room.centers, scene_path)
    true_step = _steps(room.centers, room.video_order)
    ratio = path_step.mean() / _random_mean_step(room.centers, room.video_order)
    assert ratio < 0.35, f"path mean step is {ratio:.3f}x random (measured 0.12-0.15)"
    assert np.median(path_step) < 1.5 * np.median(true_step)


def test_distractors_are_flagged_or_at_an_end(room_with_distractors: Ordered) -> None:
    o = room_with_distractors
    assert len(o.distractors) == 5
    assert len(o.outliers - o.distractors) <= 2, "scene frames wrongly flagged as outliers"
    m = len(o.path)
    end = math.ceil(0.1 * m)
    pos = {n: i for i, n in enumerate(o.path)}
    misplaced = [
        (d, pos[d]) for d in o.distractors if d not in o.outliers and end <= pos[d] < m - end
    ]
    assert not misplaced, f"distractors inside the path (length {m}): {misplaced}"
    scene_path = [n for n in o.path if n in o.centers]
    ratio = _steps(o.centers, scene_path).mean() / _random_mean_step(o.centers, o.video_order)
    assert ratio < 0.35, f"scene frames' mean step is {ratio:.3f}x random (measured 0.125)"
