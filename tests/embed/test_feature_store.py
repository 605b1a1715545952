"""embed's feature store written by several processes, and execution-only parameters."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from merg3r_flow.config import execution_only, params_dict
from merg3r_flow.errors import InputError
from merg3r_flow.features import FeatureOptions
from merg3r_flow.features.store import FeatureStore, write_features

pytest.importorskip("pycolmap")


def _images(root: Path, n: int) -> list[tuple[int, Path]]:
    import cv2

    rng = np.random.default_rng(0)
    items = []
    for i in range(n):
        small = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
        image = cv2.resize(small, (256, 192), interpolation=cv2.INTER_LINEAR)
        Image.fromarray(image).save(root / f"{i}.png")
        items.append((10 + i, root / f"{i}.png"))
    return items


def test_processes_write_the_features_of_one_process(tmp_path: Path) -> None:
    """SIFT over 2 processes: the same store, row for row, as one process (order kept)."""
    items = _images(tmp_path, 5)
    options = FeatureOptions(name="sift", max_keypoints=300)
    calls: list[tuple[int, int]] = []
    one = write_features(tmp_path / "one.zarr", items, options)
    two = write_features(
        tmp_path / "two.zarr", items, options, workers=2, progress=lambda d, t: calls.append((d, t))
    )
    assert one == two and one[0] > 0
    assert calls == [(i, 5) for i in range(1, 6)]
    a, b = FeatureStore(tmp_path / "one.zarr"), FeatureStore(tmp_path / "two.zarr")
    np.testing.assert_array_equal(a.image_ids, b.image_ids)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    for image_id, _ in items:
        fa, fb = a.features(image_id), b.features(image_id)
        np.testing.assert_array_equal(fa.keypoints, fb.keypoints)
        np.testing.assert_array_equal(fa.descriptors, fb.descriptors)
        assert fa.image_size == fb.image_size == (256, 192)


def test_an_error_in_a_worker_is_raised_and_nothing_is_written(tmp_path: Path) -> None:
    items = _images(tmp_path, 3)
    items.insert(1, (99, tmp_path / "gone.png"))
    with pytest.raises(InputError, match=r"gone\.png"):
        write_features(tmp_path / "f.zarr", items, FeatureOptions(name="sift"), workers=2)
    assert not (tmp_path / "f.zarr").exists()


def test_execution_only_parameters_are_not_recorded_or_hashed() -> None:
    """embed.num_workers changes how embed runs, never what it writes: manifests and parameter
    hashes leave it out, so changing it makes nothing stale."""
    from merg3r_flow.stages.embed import EmbedParams

    assert "num_workers" in execution_only(EmbedParams)
    assert params_dict(EmbedParams(num_workers=3)) == params_dict(EmbedParams())
    assert "num_workers" not in params_dict(EmbedParams())
    assert params_dict(EmbedParams(max_keypoints=100)) != params_dict(EmbedParams())


def test_a_small_store_read_whole_gives_what_per_image_reads_give(tmp_path: Path) -> None:
    items = _images(tmp_path, 3)
    write_features(tmp_path / "f.zarr", items, FeatureOptions(name="sift", max_keypoints=200))
    whole = FeatureStore(tmp_path / "f.zarr")
    by_image = FeatureStore(tmp_path / "f.zarr", preload_max_bytes=0)
    assert whole._whole is not None and by_image._whole is None
    for image_id, _ in items:
        a, b = whole.features(image_id), by_image.features(image_id)
        assert len(a) > 0 and a.image_size == b.image_size
        for x, y in ((a.keypoints, b.keypoints), (a.descriptors, b.descriptors)):
            assert x.dtype == y.dtype == np.float32
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(a.scores, b.scores)
        np.testing.assert_array_equal(whole.keypoints(image_id), by_image.keypoints(image_id))
        np.testing.assert_array_equal(whole.descriptors(image_id), by_image.descriptors(image_id))
