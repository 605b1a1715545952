"""Links between subsets that share no frame: candidates, lifted matches, the Sim(3) and its
rejection (merg3r_flow.align.links)."""

from __future__ import annotations

import numpy as np

from merg3r_flow.align.links import LinkCandidate, LinkOptions, link_candidates, measure_link
from merg3r_flow.geometry.sim3 import compose_sim3, invert_sim3
from merg3r_flow.matching.verify import lift, project
from tests.align.scene import intrinsics, make_view, orbit_cameras, random_sim3, render_depth

W, H = 160, 120


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def test_candidates_skip_connected_pairs_and_take_the_most_similar_images() -> None:
    rng = np.random.default_rng(0)
    base = [_unit(rng.normal(size=16)) for _ in range(4)]  # one "place" per subset
    desc, registered = {}, {}
    for s in range(4):
        ids = np.arange(10 * s, 10 * s + 5)
        registered[s] = ids
        for i in ids.tolist():
            desc[i] = _unit(base[s] + 0.05 * rng.normal(size=16))
    # subset 3 revisits subset 0's place with two images, 32 closest
    desc[32] = _unit(base[0] + 0.01 * rng.normal(size=16))
    desc[33] = _unit(base[0] + 0.02 * rng.normal(size=16))
    connected = {(0, 1), (1, 2), (2, 3)}
    opts = LinkOptions(partners=1, image_pairs=2)
    cands = link_candidates(registered, desc, connected, opts)
    keys = {(c.subset_a, c.subset_b) for c in cands}
    assert (0, 3) in keys and not keys & connected
    c03 = next(c for c in cands if (c.subset_a, c.subset_b) == (0, 3))
    assert c03.image_pairs.shape == (2, 2)
    assert set(c03.image_pairs[:, 0]) <= set(range(5))
    assert set(c03.image_pairs[:, 1]) == {32}  # the best pairs all have the revisiting image
    assert c03.similarity > 0.9
    # each subset proposes at most `partners` subsets; a threshold above every pair leaves none
    assert len(cands) <= 4
    assert link_candidates(registered, desc, connected, LinkOptions(min_similarity=1.0)) == []


def _two_subsets(rng: np.random.Generator):
    """Subsets 0 and 5 (no shared image) seeing the same planes, each in its own gauge."""
    K = intrinsics(W, H, 150.0)
    cams = orbit_cameras(8, rng)
    sim_a, sim_b = random_sim3(rng), random_sim3(rng)
    a = make_view(0, np.arange(4), cams[:4], K, (W, H), 0.5, sim_a)
    b = make_view(5, np.arange(10, 14), cams[4:], K, (W, H), 0.5, sim_b)
    return K, cams, a, b, compose_sim3(sim_a, invert_sim3(sim_b))


def _true_matches(K: np.ndarray, cams: np.ndarray):
    """Exact matches between image i (row i) and image j (row 4 + j - 10) on a pixel grid."""

    def matched(i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        ci, cj = cams[i], cams[4 + j - 10]
        z = render_depth(K, ci, H, W)
        ys, xs = np.mgrid[4:H:9, 4:W:9]
        xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        zi = z[ys.ravel(), xs.ravel()]
        ok = zi > 0
        X = lift(xy[ok], zi[ok], ci, K)
        uv, zj = project(X, cj, K)
        inside = (zj > 0) & (uv[:, 0] > 0) & (uv[:, 0] < W - 1) & (uv[:, 1] > 0)
        inside &= uv[:, 1] < H - 1
        return xy[ok][inside], uv[inside]

    return matched


def test_a_link_recovers_the_transform_between_the_two_gauges() -> None:
    rng = np.random.default_rng(3)
    K, cams, a, b, a_from_b = _two_subsets(rng)
    cand = LinkCandidate(0, 5, 0.9, np.array([[0, 10], [1, 11], [2, 12]]))
    link = measure_link(cand, a, b, _true_matches(K, cams), LinkOptions())
    assert link.a_from_b is not None, link.reason
    s, R, t = link.a_from_b
    assert abs(s / a_from_b[0] - 1) < 1e-3
    assert np.degrees(np.arccos(np.clip((np.trace(R @ a_from_b[1].T) - 1) / 2, -1, 1))) < 0.05
    assert np.linalg.norm(t - a_from_b[2]) < 1e-3 * max(1.0, a_from_b[0])
    assert link.image_pairs_used == 3 and link.weight > 2.9 and link.n_points >= 30
    assert link.fit is not None and link.fit.inlier_fraction > 0.99
    assert "3 of 3 image pairs" in link.reason


def test_links_without_enough_evidence_or_with_wrong_matches_are_rejected() -> None:
    rng = np.random.default_rng(4)
    K, cams, a, b, _ = _two_subsets(rng)
    exact = _true_matches(K, cams)
    one = LinkCandidate(0, 5, 0.9, np.array([[0, 10]]))
    link = measure_link(one, a, b, exact, LinkOptions())  # min_image_pairs 2
    assert link.a_from_b is None and link.weight == 0.0 and "needs 2 image pairs" in link.reason

    def shuffled(i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        xy_i, xy_j = exact(i, j)  # perceptual aliasing: every match pairs the wrong points
        return xy_i, xy_j[np.random.default_rng(i + j).permutation(len(xy_j))]

    cand = LinkCandidate(0, 5, 0.9, np.array([[0, 10], [1, 11], [2, 12]]))
    link = measure_link(cand, a, b, shuffled, LinkOptions())
    assert link.a_from_b is None and link.fit is not None
    assert link.fit.inlier_fraction < 0.5 and "perceptual aliasing" in link.reason

    def none(i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((0, 2)), np.zeros((0, 2))

    link = measure_link(cand, a, b, none, LinkOptions())
    assert link.a_from_b is None and link.image_pairs_used == 0 and link.verified_matches == 0


def test_no_links_below_min_subsets_or_when_disabled(tmp_path) -> None:
    # below min_subsets (or disabled) find_links returns before reading embed's artifacts:
    # the embed folder here does not exist, so reading it would raise
    from merg3r_flow.align.links import find_links

    rng = np.random.default_rng(6)
    _K, _cams, a, b, _ = _two_subsets(rng)
    views = {0: a, 5: b}
    missing = tmp_path / "no-embed"
    assert find_links(views, set(), missing, LinkOptions()) == []  # 2 subsets < 5
    assert find_links(views, set(), missing, LinkOptions(min_subsets=2, enabled=False)) == []
    try:
        find_links(views, set(), missing, LinkOptions(min_subsets=2))
    except Exception as exc:  # at min_subsets it does look for embed's descriptors
        assert "no-embed" in str(exc) or isinstance(exc, (FileNotFoundError, OSError))
    else:
        raise AssertionError("find_links did not read embed's artifacts at min_subsets")
