"""Feature extractors and descriptor matchers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.features import EXTRACTORS, FeatureOptions, make_extractor
from merg3r_flow.features.base import downscale, to_original
from merg3r_flow.matching.matchers import make_matcher, mutual_nn_ratio
from tests.matching.scene import render_views, true_error


def test_registry_names() -> None:
    assert list(EXTRACTORS) == ["aliked", "disk", "sift", "superpoint"]
    with pytest.raises(ConfigError, match="unknown"):
        make_extractor(FeatureOptions(name="orb"))


def test_downscale_keypoint_mapping_is_exact() -> None:
    """A pixel centre maps to the same scene point at both resolutions (OpenCV centres)."""
    image = np.zeros((120, 160, 3), np.uint8)
    small, sx, sy = downscale(image, 80)
    assert small.shape[:2] == (60, 80) and sx == sy == 0.5
    # pixel 0 of the half-size image covers original pixels 0 and 1: centre 0.5
    np.testing.assert_allclose(
        to_original(np.array([[0.0, 0.0], [79.0, 59.0]]), sx, sy), [[0.5, 0.5], [158.5, 118.5]]
    )
    same, sx, sy = downscale(image, 1000)
    assert same is image and sx == sy == 1.0


def test_mutual_nn_ratio_on_known_descriptors() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 16)).astype(np.float32)
    perm = rng.permutation(50)
    b = a[perm] + 0.01 * rng.normal(size=(50, 16)).astype(np.float32)
    b = np.concatenate([b, rng.normal(size=(10, 16)).astype(np.float32) * 5])  # distractors
    m = mutual_nn_ratio(a, b, ratio=0.8, block_rows=7)
    assert len(m) == 50
    np.testing.assert_array_equal(perm[m.indices[:, 1]], m.indices[:, 0])
    assert np.all((m.scores > 0) & (m.scores <= 1))
    # an ambiguous descriptor (two equal candidates) fails the ratio test
    amb = mutual_nn_ratio(a[:1], np.concatenate([a[:1], a[:1]]), ratio=0.8)
    assert len(amb) == 0
    assert len(mutual_nn_ratio(a[:0], b)) == 0


@pytest.mark.parametrize("mutual", [True, False])
def test_mutual_nn_ratio_equals_brute_force(mutual: bool) -> None:
    """Against the definition on the full float64 distance matrix (blocks of 37 rows; one
    column too: no second neighbour)."""
    rng = np.random.default_rng(4)
    for k0, k1 in ((120, 90), (53, 1), (1, 40)):
        a = rng.normal(size=(k0, 8)).astype(np.float32)
        b = rng.normal(size=(k1, 8)).astype(np.float32)
        d = np.sqrt(((a[:, None].astype(np.float64) - b[None]) ** 2).sum(-1))
        nn = d.argmin(1)
        d1 = d[np.arange(k0), nn]
        d2 = np.sort(d, axis=1)[:, 1] if k1 >= 2 else np.full(k0, np.inf)
        keep = d1 < 0.9 * d2
        if mutual:
            keep &= d.argmin(0)[nn] == np.arange(k0)
        else:  # one i per j, the best score
            score = 1 - d1 / d2
            for j in np.unique(nn[keep]):
                rows = np.flatnonzero(keep & (nn == j))
                keep[rows[rows != rows[np.argmax(score[rows])]]] = False
        m = mutual_nn_ratio(a, b, ratio=0.9, mutual=mutual, block_rows=37)
        expected = np.stack([np.flatnonzero(keep), nn[keep]], 1)
        np.testing.assert_array_equal(m.indices, expected)
        want = np.where(np.isfinite(d2[keep]), 1 - d1[keep] / d2[keep], 0.0)
        np.testing.assert_allclose(m.scores, want, atol=1e-4)


def test_sift_matches_are_precise_on_synthetic_views() -> None:
    views = render_views([0, 1], total=40)
    ex = make_extractor(FeatureOptions(name="sift", max_keypoints=1024))
    f0, f1 = (ex.extract(im) for im in views.images)
    assert f0.image_size == (160, 120) and f0.descriptors.shape[1] == 128
    assert f0.keypoints.dtype == np.float32 and len(f0) > 100
    m = make_matcher("sift").match(f0, f1)
    assert len(m) > 50
    err = true_error(f0.keypoints[m.indices[:, 0]], f1.keypoints[m.indices[:, 1]], views, 0, 1)
    assert np.mean(err < 3.0) > 0.9


def test_sift_resized_extraction_reports_original_pixels() -> None:
    views = render_views([0, 1], total=40, width=320, height=240)
    ex = make_extractor(FeatureOptions(name="sift", resize_max_side=160))
    f0, f1 = (ex.extract(im) for im in views.images)
    assert f0.image_size == (320, 240)
    assert f0.keypoints[:, 0].max() > 200  # original-resolution coordinates
    m = make_matcher("sift").match(f0, f1)
    err = true_error(f0.keypoints[m.indices[:, 0]], f1.keypoints[m.indices[:, 1]], views, 0, 1)
    assert len(m) > 30 and np.mean(err < 6.0) > 0.85


def test_superpoint_needs_weights(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"features\.weights"):
        make_extractor(FeatureOptions(name="superpoint"))
    with pytest.raises(InputError, match="not found"):
        make_extractor(FeatureOptions(name="superpoint", weights=tmp_path / "none.pth"))
    import torch

    torch.save({"conv1a.weight": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(InputError, match="not a SuperPoint"):
        make_extractor(FeatureOptions(name="superpoint", weights=tmp_path / "bad.pth"))


def test_superpoint_runs_with_supplied_weights(tmp_path: Path) -> None:
    """Random weights in the official layout load, and features come out in original pixels."""
    import torch

    from merg3r_flow.features.superpoint import build_network

    torch.manual_seed(0)
    torch.save(build_network().state_dict(), tmp_path / "sp.pth")
    ex = make_extractor(
        FeatureOptions(name="superpoint", weights=tmp_path / "sp.pth", max_keypoints=200)
    )
    views = render_views([0], total=40)
    f = ex.extract(views.images[0])
    assert f.descriptors.shape == (len(f), 256) and 0 < len(f) <= 200
    assert np.all((f.keypoints >= 0) & (f.keypoints <= [159, 119]))
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    assert make_matcher("superpoint").name == "mnn"  # no LightGlue weights given


def test_aliked_lightglue_on_real_images(shared_data: Path) -> None:
    """ALIKED + LightGlue (bundled weights, offline) on two real neighbouring views."""
    from merg3r_flow.imageio import load_rgb

    images = sorted((shared_data / "temple_ring" / "images").iterdir())
    im0, im1 = load_rgb(images[0]), load_rgb(images[1])
    ex = make_extractor(FeatureOptions(name="aliked", max_keypoints=512, resize_max_side=320))
    f0, f1 = ex.extract(im0), ex.extract(im1)
    m = make_matcher("aliked").match(f0, f1)
    h, w = im0.shape[:2]
    assert f0.image_size == (w, h) and f0.descriptors.shape == (512, 128)
    assert f0.keypoints[:, 0].max() > 320  # mapped back to the 640 px original
    assert len(m) > 50
    assert np.all(m.indices[:, 0] < 512) and len(np.unique(m.indices[:, 1])) == len(m)


def test_disk_runs_offline_on_a_synthetic_view() -> None:
    views = render_views([0], total=40, width=320, height=240)
    ex = make_extractor(FeatureOptions(name="disk", max_keypoints=256, resize_max_side=160))
    f = ex.extract(views.images[0])
    assert f.descriptors.shape == (len(f), 128) and 0 < len(f) <= 256
    assert f.image_size == (320, 240)
    assert np.all((f.keypoints >= -0.5) & (f.keypoints <= [319.5, 239.5]))
    assert f.keypoints[:, 0].max() > 200  # original-resolution coordinates
