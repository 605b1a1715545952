"""Property-based tests (hypothesis): the Sim(3) solvers, the track builder, artifact round trips.

(The partition invariants are in tests/partitioning/test_partition_properties.py.)

The round trips include NaN and infinities in untyped ``dict[str, Any]`` fields (manifest
``params``/``summary``, ``backend_options``): they are written as the JSON constants and read
back as floats, never as null. They are compared by ``repr``, since NaN != NaN.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from merg3r_flow.align.irls import irls_sim3
from merg3r_flow.geometry.sim3 import apply_sim3, compose_sim3, invert_sim3, umeyama
from merg3r_flow.tracks.unionfind import build_tracks, connected_components

FAST = settings(max_examples=60, deadline=None)
# artifact writes fsync every file: fewer examples
ROUND_TRIP = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@st.composite
def sim3s(draw: st.DrawFn) -> tuple[float, np.ndarray, np.ndarray]:
    """A random similarity: scale log-uniform in [1e-2, 1e2], uniform rotation, |t| <= 100."""
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    assume(np.linalg.norm(q) > 0.1)
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    s = 10 ** draw(st.floats(-2, 2))
    t = np.array([draw(st.floats(-100, 100)) for _ in range(3)])
    return s, R, t


def _points(seed: int, n: int, spread: float) -> np.ndarray:
    """[n, 3] points with a well-conditioned spread (no collinear sets)."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * spread
    assume(np.linalg.svd(pts - pts.mean(0), compute_uv=False)[-1] > 1e-3 * spread)
    return pts


def _close(a: tuple, b: tuple, tol: float) -> bool:
    s_a, R_a, t_a = a
    s_b, R_b, t_b = b
    t_scale = 1.0 + float(np.linalg.norm(t_b))
    return (
        abs(s_a / s_b - 1) < tol
        and float(np.abs(R_a - R_b).max()) < tol
        and float(np.linalg.norm(t_a - t_b)) < tol * t_scale * max(1.0, s_b)
    )


@FAST
@given(sim=sim3s(), seed=st.integers(0, 2**31), n=st.integers(4, 40), spread=st.floats(0.1, 50))
def test_umeyama_recovers_an_exact_similarity(sim: tuple, seed: int, n: int, spread: float) -> None:
    src = _points(seed, n, spread)
    dst = apply_sim3(sim, src)
    fit = umeyama(src, dst)
    s, R, _t = fit
    assert s > 0 and abs(np.linalg.det(R) - 1) < 1e-9
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert _close(fit, sim, 1e-6)
    # the inverse problem gives the inverse transform
    assert _close(umeyama(dst, src), invert_sim3(sim), 1e-6)


@FAST
@given(
    sim=sim3s(),
    other=sim3s(),
    seed=st.integers(0, 2**31),
    n=st.integers(4, 30),
    junk=st.integers(1, 10),
)
def test_umeyama_ignores_zero_weight_points_and_commutes_with_a_change_of_frame(
    sim: tuple, other: tuple, seed: int, n: int, junk: int
) -> None:
    src = _points(seed, n, 5.0)
    rng = np.random.default_rng(seed + 1)
    dst = apply_sim3(sim, src) + rng.normal(size=src.shape) * 0.05 * sim[0]
    w = rng.uniform(0.1, 1.0, n)
    bad_src = rng.normal(size=(junk, 3)) * 100
    bad_dst = rng.normal(size=(junk, 3)) * 100
    base = umeyama(src, dst, w)
    padded = umeyama(
        np.vstack([src, bad_src]), np.vstack([dst, bad_dst]), np.concatenate([w, np.zeros(junk)])
    )
    assert _close(padded, base, 1e-8)
    # moving the destination by a similarity moves the fit by the same similarity
    moved = umeyama(src, apply_sim3(other, dst), w)
    assert _close(moved, compose_sim3(other, base), 1e-6)


@settings(max_examples=30, deadline=None)
@given(sim=sim3s(), seed=st.integers(0, 2**31), n=st.integers(6, 60))
def test_irls_recovers_an_exact_similarity_and_is_order_free(sim: tuple, seed: int, n: int) -> None:
    src = _points(seed, n, 3.0)
    dst = apply_sim3(sim, src)
    fit = irls_sim3(src, dst)
    assert abs(np.linalg.det(fit.R) - 1) < 1e-9 and fit.s > 0
    assert _close(fit.sim3, sim, 1e-6)
    assert fit.inlier_fraction == 1.0 and fit.n_points == n
    assert math.isfinite(fit.cost) and fit.median_residual < 1e-6 * max(1.0, sim[0])
    perm = np.random.default_rng(seed).permutation(n)
    assert _close(irls_sim3(src[perm], dst[perm]).sim3, fit.sim3, 1e-6)


# --------------------------------------------------------------------------- tracks


def _components_reference(num_nodes: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    parent = list(range(num_nodes))

    def find(a: int) -> int:
        while parent[a] != a:
            a = parent[a]
        return a

    for a, b in zip(u.tolist(), v.tolist(), strict=True):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    return np.array([find(a) for a in range(num_nodes)], np.int64)


@FAST
@given(
    n=st.integers(1, 60),
    edges=st.lists(st.tuples(st.integers(0, 59), st.integers(0, 59)), max_size=120),
)
def test_connected_components_match_a_plain_union_find(
    n: int, edges: list[tuple[int, int]]
) -> None:
    e = np.array([(a % n, b % n) for a, b in edges], np.int64).reshape(-1, 2)
    got = connected_components(n, e[:, 0], e[:, 1])
    assert np.array_equal(got, _components_reference(n, e[:, 0], e[:, 1]))


matches = st.lists(
    st.tuples(
        st.integers(0, 5), st.integers(0, 7), st.integers(0, 5), st.integers(0, 7), st.floats(0, 1)
    ).filter(lambda m: m[0] != m[2]),
    max_size=80,
)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(edges=matches)
def test_tracks_are_consistent_subsets_of_the_match_graph(edges: list[tuple]) -> None:
    arr = np.array([m[:4] for m in edges], np.int64).reshape(-1, 4)
    score = np.array([m[4] for m in edges], np.float64)
    g = build_tracks(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], score)
    obs = list(zip(g.image.tolist(), g.keypoint.tolist(), strict=True))
    assert len(set(obs)) == len(obs)  # a keypoint is in one track at most
    assert obs == sorted(obs)
    assert set(g.track.tolist()) == set(range(g.num_tracks))
    # node ids for the reference: the input graph's components
    nodes = sorted({(a, b) for a, b, _c, _d in arr.tolist()} | {(c, d) for _a, _b, c, d in arr})
    index = {node: i for i, node in enumerate(nodes)}
    u = np.array([index[(a, b)] for a, b, _c, _d in arr.tolist()], np.int64)
    v = np.array([index[(c, d)] for _a, _b, c, d in arr.tolist()], np.int64)
    comp = _components_reference(len(nodes), u, v)
    members: dict[int, list[tuple[int, int]]] = {}
    for t, o in zip(g.track.tolist(), obs, strict=True):
        members.setdefault(t, []).append(o)
    for track in members.values():
        assert len(track) >= 2
        images = [i for i, _k in track]
        assert len(set(images)) == len(images)  # never two keypoints of one image
        assert len({comp[index[o]] for o in track}) == 1  # within one matched component
    if g.conflicting == 0:
        # no conflict: the tracks are exactly the matched components, nothing dropped
        expected = {}
        for node, c in zip(nodes, comp.tolist(), strict=True):
            expected.setdefault(c, set()).add(node)
        assert sorted(map(sorted, expected.values())) == sorted(map(sorted, members.values()))
        assert g.removed_edges == 0 and g.dropped_singletons == 0


# --------------------------------------------------------------------------- artifacts

text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=20)
# any float, NaN and infinities included: untyped fields keep them (see the module docstring)
floats = st.floats()


@st.composite
def catalog_rows(draw: st.DrawFn) -> list[dict]:
    n = draw(st.integers(0, 12))
    rows = []
    for i in range(n):
        bad = draw(st.booleans())
        rows.append(
            {
                "image_id": i,
                "relpath": draw(text),
                "width": draw(st.integers(0, 2**31 - 1)),
                "height": draw(st.integers(0, 2**31 - 1)),
                "channels": draw(st.sampled_from([1, 2, 3, 4])),
                "bit_depth": draw(st.sampled_from([8, 16])),
                "size_bytes": draw(st.integers(0, 2**62)),
                "sha256": draw(st.text("0123456789abcdef", min_size=64, max_size=64)),
                "duplicate_of": draw(st.none() | st.integers(0, max(i - 1, 0))),
                "status": "bad" if bad else "ok",
                "reason": draw(text) if bad else None,
                "usable": draw(st.booleans()) and not bad,
            }
        )
    return rows


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("roundtrip")


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(rows=catalog_rows())
def test_parquet_round_trip(scratch: Path, rows: list[dict]) -> None:
    from merg3r_flow.schemas.artifacts import CatalogRow
    from merg3r_flow.store import read_table, write_rows

    path = scratch / "catalog.parquet"
    write_rows(path, CatalogRow, rows)
    assert read_table(path, CatalogRow).to_pylist() == rows


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    n=st.integers(0, 20),
    d=st.integers(1, 16),
    seed=st.integers(0, 2**31),
    backend=text,
    options=st.dictionaries(
        text, st.integers() | floats | text | st.lists(floats, max_size=3), max_size=4
    ),
)
def test_zarr_round_trip(
    scratch: Path, n: int, d: int, seed: int, backend: str, options: dict
) -> None:
    from merg3r_flow.schemas.artifacts import DescriptorsGroup
    from merg3r_flow.store import open_zarr, write_zarr

    rng = np.random.default_rng(seed)
    arrays = {
        "image_ids": rng.integers(-(2**62), 2**62, n),
        "descriptors": rng.standard_normal((n, d)).astype(np.float32),
    }
    attrs = DescriptorsGroup(
        backend=backend, backend_options=options, dimension=d, image_root="/x y/é"
    )
    path = scratch / "descriptors.zarr"
    write_zarr(path, DescriptorsGroup, attrs, arrays)
    group, got = open_zarr(path, DescriptorsGroup)
    assert repr(got) == repr(attrs)
    for key, value in arrays.items():
        stored = group[key][...]
        assert stored.dtype == value.dtype and np.array_equal(stored, value)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    params=st.dictionaries(text, st.integers() | st.booleans() | text | st.none(), max_size=5),
    summary=st.dictionaries(text, st.integers() | floats, max_size=5),
    wall=st.floats(0, 1e6),
    unit=st.none() | text,
)
def test_manifest_json_round_trip(
    scratch: Path, params: dict, summary: dict, wall: float, unit: str | None
) -> None:
    from datetime import UTC, datetime

    from merg3r_flow.schemas.manifest import Manifest, OutputRecord
    from merg3r_flow.store import read_json, write_json

    manifest = Manifest(
        stage="s",
        unit=unit,
        params=params,
        params_hash="b2:00",
        inputs={"a": "b2:01"},
        outputs={"x.parquet": OutputRecord(hash="b2:02", bytes=3)},
        output_hash="b2:03",
        package_version="0",
        started_at=datetime(2026, 1, 1, tzinfo=UTC),
        finished_at=datetime(2026, 1, 2, tzinfo=UTC),
        wall_time_s=wall,
        peak_rss_bytes=1,
        device="cpu",
        summary=summary,
    )
    path = scratch / "manifest.json"
    write_json(path, manifest)
    got = read_json(path, Manifest)
    assert repr(got.summary) == repr(manifest.summary)  # NaN-aware
    assert got.model_copy(update={"summary": {}}) == manifest.model_copy(update={"summary": {}})
