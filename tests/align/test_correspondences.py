"""Correspondences through original-image pixels, confidence filtering, pair alignment."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.align.correspondences import (
    CorrespondenceOptions,
    normalise_confidence,
    shared_correspondences,
)
from merg3r_flow.align.pairwise import PairOptions, align_pair
from merg3r_flow.align.views import SubsetView, original_grid, sample_frame, unproject
from merg3r_flow.errors import ArtifactError
from merg3r_flow.geometry.rotations import relative_rotation_angle
from merg3r_flow.geometry.sim3 import apply_sim3, compose_sim3, invert_sim3
from tests.align.scene import intrinsics, make_view, orbit_cameras, random_sim3

W, H = 320, 240
#: the dense fit whenever it is trusted (the held-out choice prefers exact cameras here)
DENSE = PairOptions(evidence="dense")


def _pair(rng: np.random.Generator, scale_a: float, scale_b: float, **kw_b):
    cams = orbit_cameras(9, rng)
    K = intrinsics(W, H, 260.0)
    a_w, b_w = random_sim3(rng), random_sim3(rng)
    a = make_view(0, np.arange(0, 6), cams[:6], K, (W, H), scale_a, a_w)
    b = make_view(1, np.arange(3, 9), cams[3:], K, (W, H), scale_b, b_w, **kw_b)
    return a, b, compose_sim3(a_w, invert_sim3(b_w))


def _err(sim, true) -> tuple[float, float, float]:
    return (
        float(np.degrees(relative_rotation_angle(sim[1], true[1]))),
        abs(sim[0] / true[0] - 1.0),
        float(np.linalg.norm(sim[2] - true[2]) / true[0]),
    )


def test_points_correspond_through_two_prediction_resolutions() -> None:
    rng = np.random.default_rng(0)
    a, b, a_from_b = _pair(rng, 1.0, 0.55, crop=(6.0, 4.0))
    corr = shared_correspondences(a, b)
    assert corr.shared_image_ids.tolist() == [3, 4, 5]
    assert corr.n_points > 500
    # each pair is the same surface point: b's lift mapped by the true a_from_b lands on a's
    gap = np.linalg.norm(apply_sim3(a_from_b, corr.points_b) - corr.points_a, axis=1)
    assert np.median(gap) < 1e-6 * corr.depth_scale_a
    assert corr.depth_ratio == pytest.approx(a_from_b[0], rel=1e-3)
    fit = align_pair(a, b, DENSE)
    assert fit.method == "dense"
    rot, s_err, t_err = _err(fit.a_from_b, a_from_b)
    assert rot < 0.01 and s_err < 1e-4 and t_err < 1e-3  # plane creases blend a little


def test_same_resolution_nearest_lookup_is_exact() -> None:
    rng = np.random.default_rng(1)
    a, b, a_from_b = _pair(rng, 0.5, 0.5)
    opts = PairOptions(
        correspondences=CorrespondenceOptions(interpolation="nearest"), evidence="dense"
    )
    fit = align_pair(a, b, opts)
    rot, s_err, t_err = _err(fit.a_from_b, a_from_b)
    assert rot < 1e-4 and s_err < 1e-6 and t_err < 1e-6  # float32 depth maps


def test_low_confidence_garbage_is_filtered_by_the_percentile() -> None:
    rng = np.random.default_rng(2)
    a, b, a_from_b = _pair(rng, 0.5, 0.5)
    depth = np.array(b.depth)
    conf = np.array(b.confidence)
    _h, w = depth.shape[1:]
    # the left 60% of each frame of b: wrong depth (x 1.5) with low confidence
    depth[:, :, : int(0.6 * w)] *= 1.5
    conf[:, :, : int(0.6 * w)] *= 0.1
    bad = SubsetView(**{**_fields(b), "depth": depth, "confidence": conf})
    kept = align_pair(a, bad, DENSE)
    assert kept.method == "dense"
    assert kept.fit is not None and kept.fit.inlier_fraction > 0.99  # no garbage kept
    assert _err(kept.a_from_b, a_from_b)[1] < 1e-5
    everything = PairOptions(
        correspondences=CorrespondenceOptions(percentile=0.0), evidence="dense"
    )
    unfiltered = align_pair(a, bad, everything)
    assert unfiltered.n_points > 2 * kept.n_points
    # the garbage (depth x 1.5 about each camera, 60% of the points) is itself nearly
    # Sim(3)-consistent, so a consensus fit may lock onto it: never a clean (> 0.6) fit
    assert unfiltered.fit is not None and unfiltered.fit.inlier_fraction <= 0.6 + 1e-9


def _fields(v: SubsetView) -> dict:
    keys = ("subset_id", "image_ids", "cam_from_world", "K", "pred_from_orig", "original_size")
    out = {k: getattr(v, k) for k in keys}
    out.update(depth=v.depth, confidence=v.confidence, registered=v.registered)
    out["K_original"] = v.K_original
    return out


def test_unregistered_frames_are_not_shared() -> None:
    rng = np.random.default_rng(3)
    reg = np.ones(6, bool)
    reg[1] = False  # image 4 unregistered in b
    a, b, _ = _pair(rng, 0.5, 0.5, registered=reg)
    corr = shared_correspondences(a, b)
    assert corr.shared_image_ids.tolist() == [3, 5]
    assert set(np.unique(corr.frame).tolist()) <= {0, 1}


def test_too_sparse_depth_falls_back_to_cameras() -> None:
    """A dozen depth pixels per frame: too few correspondences for a dense fit, even sampled
    at the depth pixels (see the next test for sparse depth that suffices)."""
    rng = np.random.default_rng(4)
    a, b, a_from_b = _pair(rng, 0.5, 0.5)
    sparse = np.zeros_like(np.array(b.depth))
    sparse[:, ::80, ::80] = np.array(b.depth)[:, ::80, ::80]
    b2 = SubsetView(**{**_fields(b), "depth": sparse, "confidence": (sparse > 0) * 1.0})
    fit = align_pair(a, b2, DENSE)
    assert fit.method == "cameras"
    assert "correspondences" in fit.reason
    rot, s_err, t_err = _err(fit.a_from_b, a_from_b)
    assert rot < 1e-6 and s_err < 1e-6 and t_err < 1e-6
    assert 0 < fit.weight < align_pair(a, b, DENSE).weight


def test_no_shared_frames_fails_without_nan() -> None:
    rng = np.random.default_rng(5)
    cams = orbit_cameras(4, rng)
    K = intrinsics(W, H, 260.0)
    a = make_view(0, np.array([0, 1]), cams[:2], K, (W, H), 0.3, random_sim3(rng))
    b = make_view(1, np.array([2, 3]), cams[2:], K, (W, H), 0.3, random_sim3(rng))
    fit = align_pair(a, b)
    assert fit.method == "failed" and fit.a_from_b is None and fit.weight == 0.0
    assert "cannot" in fit.reason


def test_original_size_mismatch_is_an_artifact_error() -> None:
    rng = np.random.default_rng(6)
    a, b, _ = _pair(rng, 0.5, 0.5)
    sizes = b.original_size.copy()
    sizes[0] = [W + 2, H]
    b2 = SubsetView(**{**_fields(b), "original_size": sizes})
    with pytest.raises(ArtifactError, match="image 3"):
        shared_correspondences(a, b2)


def test_from_group_reads_a_mapping_lazily() -> None:
    rng = np.random.default_rng(7)
    a, _, _ = _pair(rng, 0.3, 0.3)
    group = {k: getattr(a, k) for k in ("image_ids", "cam_from_world", "K", "pred_from_orig")}
    group.update(
        original_size=a.original_size, depth=a.depth, confidence=a.confidence,
        registered=a.registered,
    )  # fmt: skip
    view = SubsetView.from_group(4, group)
    assert view.subset_id == 4 and view.K_original is None
    assert view.depth is a.depth  # not copied
    assert view.row(3) == 3
    with pytest.raises(KeyError, match="subset 4"):
        view.row(99)


def test_helpers_grid_sampling_and_unprojection() -> None:
    grid = original_grid(10, 6, 4.0)
    assert grid[:, 0].min() == pytest.approx(0.5) and grid[:, 0].max() == pytest.approx(8.5)
    depth = np.full((6, 10), 2.0)
    depth[:, 5:] = 4.0  # a depth edge between columns 4 and 5
    conf = np.ones_like(depth)
    d, _, ok = sample_frame(depth, conf, np.array([[1.5, 2.0], [4.5, 2.0], [9.0, 5.0]]))
    assert ok.tolist() == [True, False, True] and d[0] == 2.0 and d[2] == 4.0
    K = np.array([[100.0, 0, 4.5], [0, 100.0, 2.5], [0, 0, 1]])
    P = np.concatenate([np.eye(3), [[1.0], [0.0], [0.0]]], axis=1)
    pts = unproject(np.array([[4.5, 2.5]]), np.array([3.0]), K, P)
    assert np.allclose(pts, [[-1.0, 0.0, 3.0]])


def test_rank_normalisation_ties_pass() -> None:
    r, _ = normalise_confidence(np.ones(10), "rank")
    assert np.all(r == 1.0)
    r, _ = normalise_confidence(np.arange(1.0, 11.0), "rank")
    assert np.count_nonzero(r > 0.7) == 3


def test_sparse_depth_is_sampled_where_both_subsets_have_it() -> None:
    """A classical backend's depth: a few hundred scattered pixels per frame (here the same
    pixels in both subsets, as for a keypoint both triangulated, plus some each side alone).
    The regular grid almost never lands on them; sampling at the depth pixels gives exact
    correspondences, and the dense fit recovers the transform."""
    import dataclasses

    rng = np.random.default_rng(5)
    a, b, a_from_b = _pair(rng, 0.5, 0.5)
    keep = rng.random(a.depth.shape[1:]) < 0.01  # shared keypoints: 1% of the pixels
    only_a = rng.random(a.depth.shape[1:]) < 0.005
    only_b = rng.random(a.depth.shape[1:]) < 0.005

    def sparse(view: SubsetView, mask: np.ndarray) -> SubsetView:
        depth = np.where(mask[None], view.depth, 0.0).astype(np.float32)
        conf = np.where(depth > 0, rng.uniform(0.2, 1.0, depth.shape), 0.0).astype(np.float32)
        return dataclasses.replace(view, depth=depth, confidence=conf)

    sa, sb = sparse(a, keep | only_a), sparse(b, keep | only_b)
    grid_only = shared_correspondences(sa, sb, CorrespondenceOptions(sparse_below=0.0))
    corr = shared_correspondences(sa, sb)
    assert grid_only.n_candidates < 0.1 * corr.n_candidates
    assert corr.n_points >= 30
    gap = np.linalg.norm(apply_sim3(a_from_b, corr.points_b) - corr.points_a, axis=1)
    assert np.max(gap) < 1e-4 * corr.depth_scale_a  # each one the same surface point
    fit = align_pair(sa, sb, DENSE)
    assert fit.method == "dense", fit.reason
    rot, s_err, t_err = _err(fit.a_from_b, a_from_b)
    assert rot < 0.05 and s_err < 1e-3 and t_err < 5e-3


def test_an_edge_chosen_on_held_out_cameras_weighs_by_its_held_out_error() -> None:
    rng = np.random.default_rng(6)
    a, b, _ = _pair(rng, 0.5, 0.5)
    fit = align_pair(a, b)  # evidence: held_out
    error = fit.scores[fit.method.replace("dense-irls", "dense")]
    n_kept = fit.kept_image_ids.size
    assert fit.weight == pytest.approx(n_kept / (1.0 + (error / 0.05) ** 2))
    tight = align_pair(a, b, PairOptions(held_out_scale=1e-12))  # errors ~1e-10 here
    assert tight.weight < 1e-3 * fit.weight and tight.a_from_b is not None
