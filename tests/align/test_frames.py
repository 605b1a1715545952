"""Per-frame consistency of shared frames, the hybrid camera estimate and the held-out choice."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.align.correspondences import shared_correspondences
from merg3r_flow.align.fallback import sim3_from_cameras
from merg3r_flow.align.frames import frame_consensus, held_out_score, sim3_hybrid
from merg3r_flow.align.pairwise import PairOptions, align_pair
from merg3r_flow.align.views import SubsetView, camera_centers
from merg3r_flow.backends.simulated import random_rotation
from merg3r_flow.geometry.rotations import relative_rotation_angle, so3_exp
from merg3r_flow.geometry.sim3 import Sim3, apply_sim3, compose_sim3, invert_sim3, transform_poses
from tests.align.scene import intrinsics, make_view, orbit_cameras, random_sim3

W, H = 160, 120
N_SHARED = 6


def _perturb(cams: np.ndarray, rng: np.random.Generator, rot_deg: float, centre: float):
    out = cams.copy()
    for i in range(len(cams)):
        R = so3_exp(rng.normal(size=3) * np.radians(rot_deg) / np.sqrt(3)) @ cams[i, :, :3]
        C = camera_centers(cams[i]) + rng.normal(size=3) * centre / np.sqrt(3)
        out[i, :, :3], out[i, :, 3] = R, -R @ C
    return out


def _with_poses(view: SubsetView, cam_from_world: np.ndarray) -> SubsetView:
    return SubsetView(
        view.subset_id, view.image_ids, cam_from_world, view.K, view.pred_from_orig,
        view.original_size, view.depth, view.confidence, view.registered, view.K_original,
    )  # fmt: skip


def _pair(seed: int, rot_deg: float = 0.0, centre: float = 0.0, bad: tuple[int, ...] = ()):
    """Subsets 0 (images 0..7) and 1 (images 2..9) sharing images 2..7; the depth maps are
    exact, the reported poses get independent noise per subset (like the simulated backend);
    ``bad`` shared images get a random pose in subset 1. Returns (a, b, true a_from_b)."""
    rng = np.random.default_rng(seed)
    cams = orbit_cameras(N_SHARED + 4, rng)
    K = intrinsics(W, H, 130.0)
    a_w, b_w = random_sim3(rng), random_sim3(rng)
    ids_a, ids_b = np.arange(0, N_SHARED + 2), np.arange(2, N_SHARED + 4)
    a = make_view(0, ids_a, cams[ids_a], K, (W, H), 0.5, a_w)
    b = make_view(1, ids_b, cams[ids_b], K, (W, H), 0.5, b_w)
    noisy_a = _perturb(cams[ids_a], rng, rot_deg, centre)
    noisy_b = _perturb(cams[ids_b], rng, rot_deg, centre)
    for image_id in bad:
        i = image_id - 2
        R = random_rotation(rng)
        C = camera_centers(noisy_b[i]) + 1.5 * rng.normal(size=3)
        noisy_b[i, :, :3], noisy_b[i, :, 3] = R, -R @ C
    a = _with_poses(a, transform_poses(noisy_a, a_w))
    b = _with_poses(b, transform_poses(noisy_b, b_w))
    return a, b, compose_sim3(a_w, invert_sim3(b_w))


def _transfer_error(sim: Sim3, true: Sim3, b: SubsetView) -> float:
    """RMS distance (subset a units / true scale = world units) between b's camera centres
    mapped by ``sim`` and by the true transform."""
    C = camera_centers(b.cam_from_world)
    d = np.linalg.norm(apply_sim3(sim, C) - apply_sim3(true, C), axis=1) / true[0]
    return float(np.sqrt(np.mean(d**2)))


def test_restrict_keeps_the_chosen_frames_and_reindexes() -> None:
    a, b, _ = _pair(0)
    corr = shared_correspondences(a, b)
    assert corr.frame_depth_ratio is not None and corr.frame_depth_ratio.shape == (N_SHARED,)
    mask = np.array([True, False, True, True, False, True])
    sub = corr.restrict(mask)
    assert sub.shared_image_ids.tolist() == [2, 4, 5, 7]
    assert set(np.unique(sub.frame).tolist()) == {0, 1, 2, 3}
    assert sub.n_points == int(np.isin(corr.frame, [0, 2, 3, 5]).sum())
    assert np.array_equal(sub.cam_from_world_b, corr.cam_from_world_b[mask])
    with pytest.raises(ValueError, match="mask"):
        corr.restrict(np.ones(3, bool))


def test_hybrid_and_held_out_score_are_exact_without_noise() -> None:
    a, b, true = _pair(1)
    corr = shared_correspondences(a, b)
    s, R, t = sim3_hybrid(corr)
    assert abs(s / true[0] - 1) < 1e-4  # float32 depth maps
    assert np.degrees(relative_rotation_angle(R, true[1])) < 1e-6
    assert _transfer_error((s, R, t), true, b) < 1e-3
    exact = held_out_score(corr, lambda c: true)
    biased = held_out_score(corr, lambda c: (true[0] * 1.05, true[1], true[2]))
    assert exact < 1e-9 < 1e-3 < biased
    # two frames only: the score cannot be computed, the check cannot decide
    two = corr.restrict(np.array([True, True, False, False, False, False]))
    assert held_out_score(two, lambda c: true) == np.inf
    assert not frame_consensus(two).checked and frame_consensus(two).inliers.all()


def test_hybrid_with_collinear_centres_uses_the_orientations() -> None:
    a, b, true = _pair(2, rot_deg=0.5)
    corr = shared_correspondences(a, b)
    line = corr.cam_from_world_a.copy()
    # put every shared camera of a (and, consistently, of b) on one line: the centres no
    # longer fix the rotation about it
    Ca = camera_centers(line)
    Ca = Ca[0] + np.outer(np.arange(N_SHARED), [1.0, 0.0, 0.0]) * true[0]
    line[:, :, 3] = -np.einsum("kij,kj->ki", line[:, :, :3], Ca)
    Cb = apply_sim3(invert_sim3(true), Ca)
    lb = corr.cam_from_world_b.copy()
    lb[:, :, 3] = -np.einsum("kij,kj->ki", lb[:, :, :3], Cb)
    from dataclasses import replace

    s, R, _ = sim3_hybrid(replace(corr, cam_from_world_a=line, cam_from_world_b=lb))
    assert np.all(np.isfinite(R)) and abs(s / true[0] - 1) < 1e-3
    assert np.degrees(relative_rotation_angle(R, true[1])) < 1.0


def test_catastrophic_shared_frames_are_rejected_before_any_fit() -> None:
    a, b, true = _pair(3, rot_deg=1.0, centre=0.02, bad=(3, 6))
    corr = shared_correspondences(a, b)
    consensus = frame_consensus(corr)
    assert consensus.checked
    assert corr.shared_image_ids[consensus.rejected].tolist() == [3, 6]
    # the plain camera average over all shared frames is ruined by the two random poses
    naive = sim3_from_cameras(corr.cam_from_world_a, corr.cam_from_world_b)
    assert np.degrees(relative_rotation_angle(naive[1], true[1])) > 5.0
    for evidence in ("held_out", "dense", "cameras", "hybrid"):
        pair = align_pair(a, b, PairOptions(evidence=evidence))
        assert pair.rejected_image_ids.tolist() == [3, 6], evidence
        assert pair.kept_image_ids.tolist() == [2, 4, 5, 7]
        assert "disagree between the two subsets and were left out" in pair.reason
        assert np.degrees(relative_rotation_angle(pair.a_from_b[1], true[1])) < 2.0, evidence
        assert _transfer_error(pair.a_from_b, true, b) < 0.1, evidence


def test_noise_level_frames_are_all_kept() -> None:
    for seed in range(4):
        a, b, _ = _pair(10 + seed, rot_deg=2.0, centre=0.04)
        consensus = frame_consensus(shared_correspondences(a, b))
        assert consensus.checked and consensus.inliers.all(), seed


def test_held_out_choice_beats_the_dense_fit_under_independent_pose_noise() -> None:
    # each subset's poses carry their own noise while the depth is exact: the lifted points
    # inherit each frame's pose error times its depth, so the cameras are the better evidence
    dense, chosen, methods = [], [], []
    for seed in range(6):
        a, b, true = _pair(20 + seed, rot_deg=1.0, centre=0.02)
        d = align_pair(a, b, PairOptions(evidence="dense"))
        h = align_pair(a, b)
        assert d.method == "dense" and set(h.scores) == {"dense", "cameras", "hybrid"}
        dense.append(_transfer_error(d.a_from_b, true, b))
        chosen.append(_transfer_error(h.a_from_b, true, b))
        methods.append(h.method)
        assert h.method == min(h.scores, key=h.scores.get)
        assert "left-out shared cameras" in h.reason and f"chose '{h.method}'" in h.reason
    assert np.mean(chosen) < 0.7 * np.mean(dense), (chosen, dense, methods)


def test_held_out_score_sees_a_wrong_scale_through_the_left_out_depth_ratios() -> None:
    from dataclasses import replace

    a, b, true = _pair(4)
    corr = shared_correspondences(a, b)
    Ca = camera_centers(corr.cam_from_world_a)
    spread = float(np.sqrt(np.mean(np.sum((Ca - Ca.mean(0)) ** 2, axis=1))))
    assert corr.extent_a is not None and corr.extent_a >= 0.5 * spread
    # a 5% scale error about the shared cameras' centroid: their own centres barely move
    c_b = camera_centers(corr.cam_from_world_b).mean(axis=0)
    s = true[0] * 1.05
    wrong = (s, true[1], true[2] + (true[0] - s) * true[1] @ c_b)
    blind = replace(corr, frame_depth_ratio=None)
    assert held_out_score(corr, lambda c: wrong) > 1.3 * held_out_score(blind, lambda c: wrong)
    assert held_out_score(corr, lambda c: true) < 1e-3
