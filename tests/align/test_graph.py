"""Subset graph: overlaps, components, reference, chaining, robust pose graph."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.align.graph import (
    Edge,
    PoseGraphOptions,
    chain,
    connected_components,
    optimise_pose_graph,
    overlap_pairs,
    pick_reference,
    solve_world_frames,
    spanning_tree,
)
from merg3r_flow.geometry.rotations import relative_rotation_angle, rotation_about_axis
from merg3r_flow.geometry.sim3 import apply_sim3, compose_sim3, invert_sim3
from tests.align.scene import random_sim3


def _truth(n: int, seed: int) -> dict[int, tuple]:
    rng = np.random.default_rng(seed)
    return {k: random_sim3(rng) for k in range(n)}


def _edge(truth, a, b, weight=1.0, noise=None) -> Edge:
    """The true a_from_b (= inv(W_a) W_b), optionally left-multiplied by ``noise`` (whose
    translation is in world units); subset scales = one world unit in that subset's units."""
    m = compose_sim3(invert_sim3(truth[a]), truth[b])
    if noise is not None:
        m = compose_sim3((noise[0], noise[1], np.asarray(noise[2]) / truth[a][0]), m)
    return Edge(a, b, m, weight, scale_a=1.0 / truth[a][0], scale_b=1.0 / truth[b][0])


def _max_error(world, truth, ref) -> tuple[float, float]:
    """Largest rotation (deg) and translation error (world units) over subsets, in the true
    world (the estimate's gauge removed through the reference)."""
    g = compose_sim3(truth[ref], invert_sim3(world[ref]))  # maps estimate world to true world
    rot, pos = 0.0, 0.0
    for k, W in world.items():
        est = compose_sim3(g, W)
        rot = max(rot, float(np.degrees(relative_rotation_angle(est[1], truth[k][1]))))
        pos = max(pos, float(np.linalg.norm(est[2] - truth[k][2])))  # world units
    return rot, pos


def test_overlap_pairs_and_components() -> None:
    reg = {0: [1, 2, 3], 1: [3, 4], 2: [4, 5, 1], 3: [9], 4: [10, 11], 5: [11]}
    pairs = overlap_pairs(reg)
    assert pairs == [(0, 1, 1), (0, 2, 1), (1, 2, 1), (4, 5, 1)]
    comps = connected_components(reg, pairs)
    assert comps == [[0, 1, 2], [4, 5], [3]]


def test_reference_is_best_connected_with_lowest_id_ties() -> None:
    assert pick_reference([0, 1, 2, 3], [(0, 1, 1.0), (1, 2, 1.0), (2, 3, 1.0)]) == 1
    assert pick_reference([0, 1, 2], [(0, 1, 5.0), (1, 2, 1.0), (0, 2, 1.0)]) == 0
    assert pick_reference([5, 7], []) == 5
    with pytest.raises(ValueError, match="no subsets"):
        pick_reference([], [])


def test_chaining_a_tree_is_exact() -> None:
    truth = _truth(6, 0)
    edges = [_edge(truth, k, k + 1) for k in range(5)]
    tree = spanning_tree(0, edges, "bfs")
    assert len(tree) == 5
    world = chain(0, tree)
    rot, pos = _max_error(world, truth, 0)
    assert rot < 1e-9 and pos < 1e-9
    (sol,) = solve_world_frames(range(6), edges)
    assert sol.method == "tree" and sol.reference == 1  # degree-2 tie: lowest id
    assert _max_error(sol.world_from_subset, truth, sol.reference)[1] < 1e-9
    assert np.all(sol.translation_error_rel < 1e-9)


def test_pose_graph_exact_on_noiseless_cycles() -> None:
    truth = _truth(8, 1)
    edges = [_edge(truth, k, (k + 1) % 8) for k in range(8)]
    edges += [_edge(truth, k, k + 2) for k in range(6)]
    (sol,) = solve_world_frames(range(8), edges)
    assert sol.method == "pose_graph"
    rot, pos = _max_error(sol.world_from_subset, truth, sol.reference)
    assert np.radians(rot) < 1e-9 and pos < 1e-9


def _corruption() -> tuple:
    return 1.3, rotation_about_axis([0.3, 1.0, 0.2], np.radians(20.0)), np.array([0.8, -0.5, 1.0])


def test_ring_with_a_corrupted_edge_beats_naive_chaining() -> None:
    truth = _truth(10, 2)
    rng = np.random.default_rng(3)
    edges = []
    for k in range(10):
        noise = (
            float(np.exp(rng.normal(scale=0.002))),
            rotation_about_axis(rng.normal(size=3), np.radians(0.1)),
            rng.normal(scale=0.002, size=3),
        )
        bad = k == 0  # a corrupted edge also shows a worse fit, so a lower weight
        edges.append(
            _edge(truth, k, (k + 1) % 10, 0.3 if bad else 1.0, _corruption() if bad else noise)
        )
    naive = chain(0, [e for e in edges if e.b == e.a + 1])  # the official code: 0-1-2-...
    naive_err = _max_error(naive, truth, 0)
    (sol,) = solve_world_frames(range(10), edges)
    pg_err = _max_error(sol.world_from_subset, truth, sol.reference)
    assert pg_err[0] < naive_err[0] and pg_err[1] < naive_err[1]


def test_redundant_graph_rejects_the_corrupted_edge() -> None:
    truth = _truth(12, 4)
    rng = np.random.default_rng(5)
    edges = []
    for k in range(12):
        for d in (1, 2):
            if k + d >= 12:
                continue
            noise = (
                float(np.exp(rng.normal(scale=0.001))),
                rotation_about_axis(rng.normal(size=3), np.radians(0.05)),
                rng.normal(scale=0.001, size=3),
            )
            edges.append(_edge(truth, k, k + d, noise=_corruption() if (k, d) == (3, 1) else noise))
    naive = chain(0, [e for e in edges if e.b == e.a + 1])
    naive_err = _max_error(naive, truth, 0)
    fixed = PoseGraphOptions(estimate_sigmas_rounds=0)  # the kernel with the configured sigmas
    (sol,) = solve_world_frames(range(12), edges, fixed)
    rot, pos = _max_error(sol.world_from_subset, truth, sol.reference)
    assert rot < 0.5 and pos < 0.02
    assert naive_err[0] > 10.0
    bad = next(i for i, e in enumerate(sol.edges) if (e.a, e.b) == (3, 4))
    assert sol.robust_weight[bad] < 0.05
    assert np.median(sol.robust_weight) > 0.5
    assert sol.rotation_error_deg[bad] > 10.0


def test_disconnected_components_get_their_own_reference() -> None:
    truth = _truth(5, 6)
    edges = [_edge(truth, 0, 1), _edge(truth, 1, 2), _edge(truth, 3, 4)]
    sols = solve_world_frames([0, 1, 2, 3, 4, 9], edges)
    assert [s.subset_ids for s in sols] == [[0, 1, 2], [3, 4], [9]]
    assert [s.reference for s in sols] == [1, 3, 9]
    assert sols[2].method == "single"
    for s in sols:
        s0, R0, t0 = s.world_from_subset[s.reference]
        assert s0 == 1.0 and np.array_equal(R0, np.eye(3)) and not np.any(t0)


def test_explicit_reference_is_honoured() -> None:
    truth = _truth(4, 7)
    edges = [_edge(truth, k, k + 1) for k in range(3)] + [_edge(truth, 0, 3)]
    (sol,) = solve_world_frames(range(4), edges, reference=3)
    assert sol.reference == 3
    assert _max_error(sol.world_from_subset, truth, 3)[1] < 1e-9


def test_pose_graph_of_100_subsets_with_noisy_edges() -> None:
    truth = _truth(100, 8)
    rng = np.random.default_rng(9)
    edges = []
    for k in range(100):
        for d in (1, 2, 3):
            if k + d < 100:
                noise = (
                    float(np.exp(rng.normal(scale=0.001))),
                    rotation_about_axis(rng.normal(size=3), np.radians(0.05)),
                    rng.normal(scale=0.001, size=3),
                )
                edges.append(_edge(truth, k, k + d, noise=noise))
    init = chain(0, [e for e in edges if e.b == e.a + 1])
    opts = PoseGraphOptions(rotation_sigma_deg=0.05, translation_sigma=0.003, log_scale_sigma=0.001)
    sol = optimise_pose_graph(0, edges, init, opts)
    # averaging over the redundant edges beats chaining the consecutive ones
    assert _max_error(sol.world_from_subset, truth, 0)[0] < _max_error(init, truth, 0)[0]
    assert 0 < sol.outer_iterations < (1 + opts.estimate_sigmas_rounds) * opts.max_iter


def test_sigmas_are_re_measured_from_the_edge_residuals() -> None:
    # rotation noise 0.2 deg per axis, translation 0.004 per axis (world units = 1 / scale_b),
    # log-scale 0.002: the configured 1 deg / 0.01 / 0.01 have the wrong ratios
    truth = _truth(30, 10)
    rng = np.random.default_rng(11)
    edges = []
    for k in range(30):
        for d in (1, 2, 3):
            if k + d < 30:
                w = rng.normal(scale=np.radians(0.2), size=3)
                noise = (
                    float(np.exp(rng.normal(scale=0.002))),
                    rotation_about_axis(w, float(np.linalg.norm(w))),
                    rng.normal(scale=0.004, size=3),
                )
                edges.append(_edge(truth, k, k + d, noise=noise))
    (sol,) = solve_world_frames(range(30), edges, PoseGraphOptions(estimate_sigmas_rounds=2))
    assert sol.method == "pose_graph" and sol.sigmas.shape == (3,)
    rot_deg, trans, log_s = sol.sigmas
    k = PoseGraphOptions().min_sigma_inflation
    # measured ratios (the common inflation aside) within 30% of the injected ones
    assert rot_deg / trans == pytest.approx(0.2 / 0.004, rel=0.3)
    assert trans / log_s == pytest.approx(0.004 / 0.002, rel=0.3)
    assert trans >= k * 0.004 * 0.7
    (fixed,) = solve_world_frames(range(30), edges, PoseGraphOptions(estimate_sigmas_rounds=0))
    assert np.allclose(fixed.sigmas, [1.0, 0.01, 0.01])


def test_far_away_subset_origins_do_not_bias_the_pose_graph() -> None:
    # every subset's cameras sit near its own point c_k, far (tens of units) from its origin;
    # edge noise is applied where the cameras are. Measured at the origins, a 0.1 deg rotation
    # disagreement looks like a large translation one, so the un-centred graph trades them
    # wrongly; re-centred on the cameras it averages the redundant edges properly.
    from merg3r_flow.align.graph import optimise_centred

    n = 12
    rng = np.random.default_rng(12)
    truth = {k: random_sim3(rng) for k in range(n)}
    centres = {k: rng.normal(scale=30.0, size=3) for k in range(n)}  # subset units
    edges = []
    for k in range(n):
        for d in (1, 2, 3):
            if k + d >= n:
                continue
            a, b = k, k + d
            m = compose_sim3(invert_sim3(truth[a]), truth[b])
            # noise about c_a: T(c_a) N T(-c_a), rotation 0.1 deg, translation 1e-3
            noise = (
                1.0,
                rotation_about_axis(rng.normal(size=3), np.radians(0.1)),
                rng.normal(scale=1e-3, size=3),
            )
            t_c = (1.0, np.eye(3), centres[a])
            about = compose_sim3(compose_sim3(t_c, noise), invert_sim3(t_c))
            m = compose_sim3(about, m)
            edges.append(Edge(a, b, m, 1.0, 1.0, 1.0))

    def camera_error(world: dict) -> float:
        g = compose_sim3(truth[0], invert_sim3(world[0]))
        return max(
            float(np.linalg.norm(apply_sim3(compose_sim3(g, world[k]), centres[k])
                                 - apply_sim3(truth[k], centres[k])))
            for k in world
        )  # fmt: skip

    init = chain(0, [e for e in edges if e.b == e.a + 1])
    plain = optimise_pose_graph(0, edges, init)
    centred = optimise_centred(0, edges, init, centres)
    assert centred.world_from_subset[0][0] == 1.0 and not np.any(centred.world_from_subset[0][2])
    assert camera_error(centred.world_from_subset) < 0.5 * camera_error(plain.world_from_subset)
    assert camera_error(centred.world_from_subset) < camera_error(init)
    # the reported per-edge errors refer to the original (un-centred) edges
    assert centred.edges == edges and np.all(centred.rotation_error_deg < 1.0)


def test_rank_components_prefers_images_over_subsets() -> None:
    """Two interleaved subsets of 40 images of one place against three subsets of 12 images of
    another (sharing frames): the place with the most distinct images comes first; on a tie of
    images, the component with more subsets, then the lowest subset id."""
    from merg3r_flow.align.graph import PoseGraphResult, rank_components
    from merg3r_flow.geometry.sim3 import identity_sim3

    def comp(*subsets: int) -> PoseGraphResult:
        return PoseGraphResult(subsets[0], {s: identity_sim3() for s in subsets}, "tree")

    registered = {
        0: np.arange(0, 40), 1: np.arange(20, 60),  # place A: 60 images
        2: np.arange(100, 112), 3: np.arange(106, 118), 4: np.arange(112, 124),  # B: 24
        5: np.arange(200, 260),  # C: 60 images, one subset
    }  # fmt: skip
    ranked = rank_components([comp(2, 3, 4), comp(5), comp(0, 1)], registered)
    assert [sorted(r.world_from_subset) for r in ranked] == [[0, 1], [5], [2, 3, 4]]


def test_select_pairs_keeps_power_of_two_offsets_and_connectivity() -> None:
    from merg3r_flow.align.graph import select_pairs

    complete = [(a, b, 4) for a in range(20) for b in range(a + 1, 20)]
    kept = select_pairs(complete, "powers_of_two")
    assert {b - a for a, b, _ in kept} == {1, 2, 4, 8, 16}
    assert len(kept) == sum(20 - d for d in (1, 2, 4, 8, 16)) < len(complete)
    assert select_pairs(complete, "all") == complete
    # a pair 3 apart that is the only link between two parts is kept
    split = [(0, 1, 5), (1, 2, 5), (2, 5, 3), (5, 6, 5), (0, 3, 1)]
    kept = select_pairs(split, "powers_of_two")
    assert (2, 5, 3) in kept and (0, 3, 1) in kept
    assert select_pairs([], "powers_of_two") == []
