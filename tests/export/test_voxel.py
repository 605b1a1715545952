"""The voxel accumulator: exact averages, the point budget, coarsening, bounded memory."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.export.voxel import (
    VoxelAccumulator,
    auto_voxel_size,
    pack_keys,
    reduce_by_key,
    unpack_keys,
)


def _brute_force(xyz, rgb, conf, voxel, origin=np.zeros(3)):
    """voxel index tuple -> (mean xyz, mean rgb, mean conf, count), by a python dict."""
    cells: dict[tuple, list] = {}
    for p, c, k in zip(xyz, rgb, conf, strict=True):
        key = tuple(np.floor((p - origin) / voxel).astype(int).tolist())
        cells.setdefault(key, []).append((p, c, k))
    out = {}
    for key, items in cells.items():
        p = np.array([i[0] for i in items])
        c = np.array([i[1] for i in items], np.float64)
        k = np.array([i[2] for i in items])
        out[key] = (p.mean(0), c.mean(0), k.mean(), len(items))
    return out


def test_pack_unpack_round_trip_with_negative_indices() -> None:
    rng = np.random.default_rng(0)
    index = rng.integers(-(2**20), 2**20, size=(1000, 3))
    index[:3] = [[-(2**20), -(2**20), -(2**20)], [2**20 - 1] * 3, [0, -1, 1]]
    assert np.array_equal(unpack_keys(pack_keys(index)), index)
    keys = pack_keys(index)
    assert len(np.unique(keys)) == len(np.unique(index, axis=0))


def test_reduce_by_key_sums_rows_sharing_a_key() -> None:
    keys = np.array([5, 1, 5, 3, 1, 5])
    sums = np.arange(12, dtype=np.float64).reshape(6, 2)
    k, s, c = reduce_by_key(keys, sums, np.ones(6, np.int64))
    assert k.tolist() == [1, 3, 5] and c.tolist() == [2, 1, 3]
    assert s.tolist() == [[2 + 8, 3 + 9], [6, 7], [0 + 4 + 10, 1 + 5 + 11]]


def test_accumulator_averages_exactly_per_voxel_across_batches() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-1.0, 1.0, size=(3000, 3))
    rgb = rng.integers(0, 256, size=(3000, 3))
    conf = rng.uniform(0.1, 1.0, size=3000)
    origin = np.array([0.05, -0.02, 0.3])
    acc = VoxelAccumulator(0.25, max_points=10_000, origin=origin, flush_points=500)
    for lo in range(0, 3000, 250):  # twelve batches, several merges
        acc.add(xyz[lo : lo + 250], rgb[lo : lo + 250], conf[lo : lo + 250])
    cloud = acc.finish()
    truth = _brute_force(xyz, rgb, conf, 0.25, origin)
    assert len(cloud) == len(truth) and acc.coarsenings == 0 and cloud.voxel_size == 0.25
    assert cloud.count.sum() == 3000 == acc.points_in
    for p, c, k, n in zip(cloud.xyz, cloud.rgb, cloud.confidence, cloud.count, strict=True):
        key = tuple(np.floor((p - origin) / 0.25).astype(int).tolist())  # mean stays inside
        mean_p, mean_c, mean_k, count = truth[key]
        assert n == count
        np.testing.assert_allclose(p, mean_p, rtol=0, atol=1e-12)
        assert np.array_equal(c, np.clip(np.rint(mean_c), 0, 255).astype(np.uint8))
        assert abs(float(k) - mean_k) < 1e-6
    assert cloud.xyz.dtype == np.float64 and cloud.rgb.dtype == np.uint8
    assert cloud.confidence.dtype == np.float32


def test_coarsening_keeps_the_budget_and_equals_a_direct_coarse_grid() -> None:
    rng = np.random.default_rng(2)
    xyz = rng.uniform(-2.0, 2.0, size=(20_000, 3))
    rgb = rng.integers(0, 256, size=(20_000, 3))
    conf = rng.uniform(size=20_000)
    acc = VoxelAccumulator(0.01, max_points=300, flush_points=1000)
    for lo in range(0, len(xyz), 1000):
        acc.add(xyz[lo : lo + 1000], rgb[lo : lo + 1000], conf[lo : lo + 1000])
        assert acc.stored_rows <= 300 + 1000 + 1000  # budget + flush size + one batch
    cloud = acc.finish()
    assert len(cloud) <= 300 and acc.coarsenings > 0
    assert cloud.voxel_size == pytest.approx(0.01 * 2**acc.coarsenings)
    # the same points binned directly on the final grid: identical voxels and means
    truth = _brute_force(xyz, rgb, conf, cloud.voxel_size)
    assert len(truth) == len(cloud) and cloud.count.sum() == len(xyz)
    got = {
        tuple(np.floor(p / cloud.voxel_size).astype(int).tolist()): (p, n)
        for p, n in zip(cloud.xyz, cloud.count, strict=True)
    }
    for key, (mean_p, _c, _k, count) in truth.items():
        p, n = got[key]
        assert n == count
        np.testing.assert_allclose(p, mean_p, atol=1e-12)
    # one voxel edge fewer doubling would have exceeded the budget
    assert len(_brute_force(xyz, rgb, conf, cloud.voxel_size / 2)) > 300


def test_far_and_non_finite_points_are_dropped_and_counted() -> None:
    acc = VoxelAccumulator(1.0, max_points=10)
    xyz = np.array([[0.5, 0.5, 0.5], [np.nan, 0, 0], [3e6, 0, 0], [-(2.0**20) - 1, 0, 0]])
    acc.add(xyz, np.zeros((4, 3)), np.ones(4))
    cloud = acc.finish()
    assert len(cloud) == 1 and acc.dropped == 3 and acc.points_in == 4
    assert np.all(np.isfinite(cloud.xyz))


def test_constructor_rejects_bad_values() -> None:
    with pytest.raises(ValueError):
        VoxelAccumulator(0.0, 10)
    with pytest.raises(ValueError):
        VoxelAccumulator(float("nan"), 10)
    with pytest.raises(ValueError):
        VoxelAccumulator(1.0, 0)


def test_auto_voxel_size_from_extent_and_footprint() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(0.0, 10.0, size=(5000, 3))
    pts[0] = [1e6, 1e6, 1e6]  # one far outlier does not inflate the extent
    v = auto_voxel_size(pts, 10_000)
    assert v == pytest.approx(np.sqrt(3) * 9.8 / 100, rel=0.05)
    assert auto_voxel_size(pts, 10_000, footprint=1.0) == 1.0  # never finer than the footprint
    assert auto_voxel_size(pts, 10_000, footprint=1e-6) == pytest.approx(v)
    assert auto_voxel_size(np.zeros((0, 3)), 100, footprint=0.2) == 0.2
    assert auto_voxel_size(np.zeros((0, 3)), 100) is None
