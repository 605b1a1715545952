"""Union-find tracks, conflict splitting, track positions and DLT triangulation."""

from __future__ import annotations

import numpy as np

from merg3r_flow.features import FeatureOptions, make_extractor
from merg3r_flow.matching.matchers import make_matcher
from merg3r_flow.matching.verify import DepthView, lift, project, sample_depth, verify_matches
from merg3r_flow.tracks import (
    ObservedCameras,
    TriangulationOptions,
    build_tracks,
    connected_components,
    locate_tracks,
    sample_colours,
    triangulate_tracks,
)
from merg3r_flow.tracks.positions import FROM_DEPTH, FROM_TRIANGULATION
from tests.matching.scene import render_views


def _groups(tg) -> set[frozenset[tuple[int, int]]]:
    out: dict[int, set[tuple[int, int]]] = {}
    for t, i, k in zip(tg.track, tg.image, tg.keypoint, strict=True):
        out.setdefault(int(t), set()).add((int(i), int(k)))
    return {frozenset(v) for v in out.values()}


def test_connected_components_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    n = 300
    u = rng.integers(0, n, 250)
    v = rng.integers(0, n, 250)
    label = connected_components(n, u, v)
    # brute force: repeated relaxation of min labels
    ref = np.arange(n)
    changed = True
    while changed:
        changed = False
        for a, b in zip(u, v, strict=True):
            m = min(ref[a], ref[b])
            if ref[a] != m or ref[b] != m:
                ref[a] = ref[b] = m
                changed = True
    np.testing.assert_array_equal(label, ref)


def test_hand_built_tracks() -> None:
    # chain (0,1)-(1,4)-(2,7) and a separate pair (0,2)-(3,3); a duplicated match edge
    i0 = np.array([0, 1, 0, 0])
    k0 = np.array([1, 4, 2, 1])
    i1 = np.array([1, 2, 3, 1])
    k1 = np.array([4, 7, 3, 4])
    tg = build_tracks(i0, k0, i1, k1)
    assert tg.num_tracks == 2 and tg.conflicting == 0 and tg.removed_edges == 0
    assert _groups(tg) == {
        frozenset({(0, 1), (1, 4), (2, 7)}),
        frozenset({(0, 2), (3, 3)}),
    }
    assert sorted(tg.lengths().tolist()) == [2, 3]


def test_conflicting_track_is_split_at_weakest_edge() -> None:
    """(0,1)-(1,1)-(2,1)-(0,5): image 0 twice; the weakest edge (2,1)-(0,5) goes."""
    i0 = np.array([0, 1, 2, 3])
    k0 = np.array([1, 1, 1, 0])
    i1 = np.array([1, 2, 0, 0])
    k1 = np.array([1, 1, 5, 5])
    score = np.array([0.9, 0.8, 0.1, 0.7])
    tg = build_tracks(i0, k0, i1, k1, score)
    assert tg.conflicting == 1 and tg.removed_edges == 1
    assert _groups(tg) == {
        frozenset({(0, 1), (1, 1), (2, 1)}),
        frozenset({(0, 5), (3, 0)}),
    }
    # every track holds each image at most once
    pairs = np.stack([tg.track, tg.image], 1)
    assert len(np.unique(pairs, axis=0)) == len(pairs)


def test_conflict_leaving_singleton_is_counted() -> None:
    """(0,1)-(1,1)-(0,2): keypoints 1 and 2 of image 0 conflict; one gets dropped alone."""
    tg = build_tracks(
        np.array([0, 1]), np.array([1, 1]), np.array([1, 0]), np.array([1, 2]), np.array([0.9, 0.2])
    )
    assert tg.num_tracks == 1 and tg.dropped_singletons == 1 and tg.removed_edges == 1
    assert _groups(tg) == {frozenset({(0, 1), (1, 1)})}


def test_many_random_matches_no_conflicts_survive() -> None:
    rng = np.random.default_rng(1)
    e = 200_000
    i0 = rng.integers(0, 50, e)
    i1 = (i0 + rng.integers(1, 5, e)) % 50
    tg = build_tracks(i0, rng.integers(0, 2000, e), i1, rng.integers(0, 2000, e), rng.random(e))
    pairs = np.stack([tg.track, tg.image], 1)
    assert len(np.unique(pairs, axis=0)) == len(pairs)
    assert tg.lengths().min() >= 2


def _random_cameras(n: int, rng: np.random.Generator) -> np.ndarray:
    from merg3r_flow.synth.trajectories import look_at

    cams = []
    for a in np.linspace(0, 1.0, n):
        c = np.array([4 * np.cos(a), 4 * np.sin(a), 0.3 * rng.normal()])
        cams.append(look_at(c, rng.normal(scale=0.1, size=3)))
    return np.stack(cams)


def test_dlt_is_exact_on_noiseless_data_and_rejects_bad_geometry() -> None:
    rng = np.random.default_rng(0)
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    cams = _random_cameras(5, rng)
    X = rng.uniform(-1, 1, size=(40, 3))
    track = np.repeat(np.arange(40), 5)
    cam_obs = np.tile(cams, (40, 1, 1))
    xy = np.stack(
        [
            project(X[t : t + 1], cams[o], K)[0][0]
            for t, o in zip(track, np.tile(np.arange(5), 40), strict=True)
        ]
    )
    Ko = np.broadcast_to(K, (len(track), 3, 3))
    tri = triangulate_tracks(track, xy, cam_obs, Ko, 40)
    np.testing.assert_allclose(tri.xyz, X, atol=1e-8)
    assert tri.valid.all() and tri.error_px.max() < 1e-6
    assert np.all(tri.confidence > 0.9)

    # cheirality: a point seen "behind" a camera (mirrored through it) is rejected
    behind = 2 * (-cams[0][:, :3].T @ cams[0][:, 3]) - X[0]
    uv_b = np.stack([project(behind[None], cams[o], K)[0][0] for o in range(2)])
    tri_b = triangulate_tracks(np.zeros(2, np.int64), uv_b, cams[:2], Ko[:2], 1)
    assert not tri_b.in_front[0] and not tri_b.valid[0]

    # a tiny baseline gives a tiny triangulation angle: rejected
    near = cams[:2].copy()
    near[1] = cams[0].copy()
    near[1][:, 3] += np.array([1e-4, 0, 0])
    uv_n = np.stack([project(X[1:2], near[o], K)[0][0] for o in range(2)])
    tri_n = triangulate_tracks(
        np.zeros(2, np.int64), uv_n, near, Ko[:2], 1, TriangulationOptions(min_angle_deg=1.0)
    )
    assert tri_n.angle_deg[0] < 0.1 and not tri_n.valid[0]


def test_track_positions_equal_gt_surface_points() -> None:
    """Three views, SIFT matches, exact depth: track points lie on the GT surface."""
    frames = [0, 1, 2]
    views = render_views(frames, total=40)
    ex = make_extractor(FeatureOptions(name="sift", max_keypoints=1024))
    feats = [ex.extract(im) for im in views.images]
    matcher = make_matcher("sift")
    ident = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    dviews = [DepthView(views.depth[i], ident) for i in range(3)]
    edges = []
    for a, b in ((0, 1), (1, 2), (0, 2)):
        m = matcher.match(feats[a], feats[b])
        xy0 = feats[a].keypoints[m.indices[:, 0]]
        xy1 = feats[b].keypoints[m.indices[:, 1]]
        z0, z1 = sample_depth(dviews[a], xy0), sample_depth(dviews[b], xy1)
        ver = verify_matches(xy0, xy1, views.cams[a], views.K, views.cams[b], views.K, z0, z1)
        idx = m.indices[ver.mask]
        edges.append(
            (np.full(len(idx), a), idx[:, 0], np.full(len(idx), b), idx[:, 1], m.scores[ver.mask])
        )
    cat = [np.concatenate([e[j] for e in edges]) for j in range(5)]
    tg = build_tracks(*cat)
    assert tg.num_tracks > 50 and tg.lengths().max() == 3
    xy = np.stack([feats[i].keypoints[k] for i, k in zip(tg.image, tg.keypoint, strict=True)])
    z = np.array([sample_depth(dviews[i], p[None])[0] for i, p in zip(tg.image, xy, strict=True)])
    conf = np.full(len(z), 2.0)
    colour = np.stack(
        [sample_colours(views.images[i], p[None])[0] for i, p in zip(tg.image, xy, strict=True)]
    )
    cams = ObservedCameras(tg.image, views.cams, np.repeat(views.K[None], len(views.cams), 0))
    pts = locate_tracks(tg.track, tg.num_tracks, xy, cams, z, conf, colour)
    assert np.all(pts.method == FROM_DEPTH) and pts.valid.all()
    np.testing.assert_allclose(pts.confidence, 2.0)
    # GT surface: re-lift every track point's projection into its first image
    _, first = np.unique(tg.track, return_index=True)
    uv, zc = [], []
    for t in range(tg.num_tracks):
        i = tg.image[first[t]]
        p, d = project(pts.xyz[t][None], views.cams[i], views.K)
        uv.append(p[0])
        zc.append(d[0])
    uv, zc = np.array(uv), np.array(zc)
    gt_z = np.array(
        [sample_depth(dviews[tg.image[first[t]]], uv[t][None])[0] for t in range(tg.num_tracks)]
    )
    rel = np.abs(zc - gt_z) / gt_z
    assert np.median(rel) < 0.01 and np.mean(rel < 0.03) > 0.9
    assert pts.colour.shape == (tg.num_tracks, 3) and pts.colour.max() > 0

    # without depth the same tracks are triangulated (same points up to matching noise)
    tri = locate_tracks(tg.track, tg.num_tracks, xy, cams, np.zeros(len(z)), conf)
    ok = tri.method == FROM_TRIANGULATION
    assert ok.mean() > 0.7
    dist = np.linalg.norm(tri.xyz[ok] - pts.xyz[ok], axis=1)
    assert np.median(dist / gt_z[ok]) < 0.02
    assert np.all((tri.confidence[ok] > 0) & (tri.confidence[ok] <= 1))


def test_weighted_mean_follows_confidence() -> None:
    """One track, two observations lifted to different points: x_l is the weighted mean."""
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    cam = np.hstack([np.eye(3), np.zeros((3, 1))])
    xy = np.array([[50.0, 50.0], [50.0, 50.0], [60.0, 50.0]])
    z = np.array([2.0, 4.0, 0.0])
    conf = np.array([3.0, 1.0, 5.0])  # the depth-less observation carries no weight
    cams = ObservedCameras.per_observation(np.stack([cam] * 3), np.stack([K] * 3))
    pts = locate_tracks(np.zeros(3, np.int64), 1, xy, cams, z, conf)
    np.testing.assert_allclose(pts.xyz[0], [0, 0, (3 * 2 + 1 * 4) / 4])
    np.testing.assert_allclose(pts.confidence[0], 4.0 / 3.0)
    np.testing.assert_allclose(lift(xy[:1], z[:1], cam, K), [[0, 0, 2.0]])


def test_node_numbering_is_the_sorted_image_keypoint_order() -> None:
    # build_tracks numbers the (image, keypoint) ends without sorting them; the numbering must
    # be np.unique's: nodes ascending by (image, keypoint), each edge end mapped to its node
    from merg3r_flow.tracks.unionfind import _node_ids

    rng = np.random.default_rng(5)
    i0, i1 = rng.integers(0, 40, 3000), rng.integers(0, 40, 3000)
    k0, k1 = rng.integers(0, 900, 3000), rng.integers(0, 900, 3000)
    i0[:5] = 39  # an image whose keypoints are few and large
    k0[:5] = 8191
    eu, ev, node_image, node_kp = _node_ids(i0, k0, i1, k1)
    key = np.concatenate([i0 * 10_000 + k0, i1 * 10_000 + k1])
    uniq, inv = np.unique(key, return_inverse=True)
    assert np.array_equal(node_image * 10_000 + node_kp, uniq)
    assert np.array_equal(np.concatenate([eu, ev]), inv.reshape(-1))


def test_tracks_from_int32_ids_are_those_of_int64_ids() -> None:
    """The track stage passes int32 image and keypoint ids and float32 scores (half the
    memory of a large match table); the tracks, conflicts and dropped edges are those of the
    same matches in int64 and float64, and the node ids stay int32 inside."""
    from merg3r_flow.tracks.unionfind import _node_ids

    rng = np.random.default_rng(3)
    e = 4000
    i0 = rng.integers(0, 30, e)
    i1 = (i0 + rng.integers(1, 4, e)) % 30  # a few images apart, so conflicts arise
    k0, k1 = rng.integers(0, 60, e), rng.integers(0, 60, e)
    w = rng.random(e)
    wide = build_tracks(i0, k0, i1, k1, w)
    narrow = build_tracks(
        i0.astype(np.int32), k0.astype(np.int32), i1.astype(np.int32), k1.astype(np.int32),
        w.astype(np.float32),
    )  # fmt: skip
    assert wide.conflicting > 0 and wide.removed_edges > 0
    for name in ("track", "image", "keypoint"):
        np.testing.assert_array_equal(getattr(narrow, name), getattr(wide, name))
    assert (narrow.num_tracks, narrow.conflicting, narrow.removed_edges) == (
        wide.num_tracks, wide.conflicting, wide.removed_edges,
    )  # fmt: skip
    eu, ev, _image, _kp = _node_ids(*(a.astype(np.int32) for a in (i0, k0, i1, k1)))
    assert eu.dtype == ev.dtype == np.int32
