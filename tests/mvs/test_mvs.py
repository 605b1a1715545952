"""The classical backend's multi-view stereo: plane sweep, round-trip consistency, source views,
and dense maps of a rendered scene against its exact depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter, map_coordinates

from merg3r_flow.geometry.cameras import distort_simple_radial, undistort_simple_radial
from merg3r_flow.mvs.consistency import consistent_views, relative_pose
from merg3r_flow.mvs.plane_sweep import INVALID_NCC, inverse_depth_planes, sweep
from merg3r_flow.mvs.subset import (
    MvsOptions,
    SparseInput,
    block_mean,
    dense_depth_maps,
    grid_rays,
    merge_sparse_dense,
    stereo_factor,
)
from merg3r_flow.mvs.views import angle_weight, select_source_views, view_scores

H, W = 60, 80
K = np.array([[70.0, 0.0, 39.5], [0.0, 70.0, 29.5], [0.0, 0.0, 1.0]])


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = gaussian_filter(rng.random((H, W)), 1.2)
    return ((tex - tex.min()) / (tex.max() - tex.min())).astype(np.float32)


def _source_of_plane(ref: np.ndarray, z: float, baseline: float, k1: float) -> np.ndarray:
    """The image a camera shifted by ``baseline`` along x (with radial ``k1``) sees of the
    reference image painted on the fronto-parallel plane at depth ``z``: built by looking each
    source pixel up in the reference (scipy, independent of the code under test)."""
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    xd = (np.stack([xs.ravel(), ys.ravel()], 1) - K[:2, 2]) / K[0, 0]
    xu = undistort_simple_radial(xd, k1)
    X_src = np.concatenate([xu * z, np.full((len(xu), 1), z)], axis=1)
    X_ref = X_src + np.array([baseline, 0.0, 0.0])  # src_from_ref = [I | (-baseline, 0, 0)]
    u = X_ref[:, 0] / X_ref[:, 2] * K[0, 0] + K[0, 2]
    v = X_ref[:, 1] / X_ref[:, 2] * K[1, 1] + K[1, 2]
    out = map_coordinates(ref, [v, u], order=1, cval=np.nan).reshape(H, W)
    out[((u < 0) | (u > W - 1) | (v < 0) | (v > H - 1)).reshape(H, W)] = np.nan
    return out.astype(np.float32)


@pytest.mark.parametrize("k1", [0.0, -0.08])
def test_sweep_recovers_a_fronto_parallel_plane(k1: float) -> None:
    ref = _texture()
    z, baseline = 2.0, 0.25
    src = np.stack(
        [_source_of_plane(ref, z, baseline, k1), _source_of_plane(ref, z, -baseline, k1)]
    )
    src_from_ref = torch.tensor(
        [[[1, 0, 0, -baseline], [0, 1, 0, 0], [0, 0, 1, 0]],
         [[1, 0, 0, baseline], [0, 1, 0, 0], [0, 0, 1, 0]]], dtype=torch.float32,
    )  # fmt: skip
    rays = torch.from_numpy(grid_rays(K, 0.0, H, W).astype(np.float32))
    planes = torch.from_numpy(inverse_depth_planes(1.0, 5.0, 48).astype(np.float32))
    depth, score = sweep(
        torch.from_numpy(ref), torch.from_numpy(src), rays, src_from_ref,
        torch.from_numpy(np.stack([K, K]).astype(np.float32)),
        torch.tensor([k1, k1], dtype=torch.float32), planes, radius=2, top_k=1,
    )  # fmt: skip
    inner = depth[4:-4, 4:-4]
    assert float((inner > 0).float().mean()) > 0.95
    rel = (inner[inner > 0] - z).abs() / z
    assert float(rel.median()) < 0.005
    assert float((rel < 0.02).float().mean()) > 0.95
    assert float(score[4:-4, 4:-4].median()) > 0.9
    # a reference pixel whose window reaches padding scores nothing
    padded = ref.copy()
    padded[:, :10] = np.nan
    depth2, score2 = sweep(
        torch.from_numpy(padded), torch.from_numpy(src), rays, src_from_ref,
        torch.from_numpy(np.stack([K, K]).astype(np.float32)),
        torch.tensor([k1, k1], dtype=torch.float32), planes,
    )  # fmt: skip
    assert bool((depth2[:, :12] == 0).all()) and bool((score2[:, :12] == INVALID_NCC).all())


def test_grid_rays_invert_the_distortion() -> None:
    rays = grid_rays(K, -0.1, H, W).reshape(-1, 2)
    xd = distort_simple_radial(rays, -0.1)
    xs, ys = np.meshgrid(np.arange(W), np.arange(H))
    pix = xd * K[0, 0] + K[:2, 2]
    np.testing.assert_allclose(pix, np.stack([xs.ravel(), ys.ravel()], 1), atol=1e-6)


def _plane_depth(z: float) -> torch.Tensor:
    return torch.full((H, W), z, dtype=torch.float32)


def test_consistency_counts_the_sources_that_agree() -> None:
    rays = torch.from_numpy(grid_rays(K, 0.0, H, W).astype(np.float32))
    ref_pose = torch.tensor([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], dtype=torch.float32)
    src_pose = torch.tensor([[1, 0, 0, -0.2], [0, 1, 0, 0], [0, 0, 1, 0]], dtype=torch.float32)
    src_from_ref = relative_pose(ref_pose, src_pose)[None]
    K_t = torch.from_numpy(K.astype(np.float32))

    def count(src_depth: torch.Tensor) -> torch.Tensor:
        return consistent_views(
            _plane_depth(2.0), rays, src_depth[None], rays[None], src_from_ref, K_t,
            torch.tensor(0.0), K_t[None], torch.tensor([0.0]),
        )  # fmt: skip

    agree = count(_plane_depth(2.0))
    # the shift moves reference pixels by 7 px to the left in the source: those near the left
    # edge leave it, every other pixel agrees
    assert bool((agree[:, 10:] == 1).all()) and bool((agree[:, :5] == 0).all())
    assert int(count(_plane_depth(2.1)).sum()) == 0  # 5 % off in depth
    assert int(count(torch.zeros(H, W)).sum()) == 0  # no source depth


def test_view_scores_prefer_a_useful_baseline() -> None:
    rng = np.random.default_rng(1)
    points = rng.normal(scale=0.3, size=(200, 3)) + np.array([0.0, 0.0, 5.0])

    def looking_at_points(angle_deg: float) -> np.ndarray:
        a = np.radians(angle_deg)  # on a circle of radius 5 around the points' centre
        centre = np.array([5 * np.sin(a), 0.0, 5.0 - 5 * np.cos(a)])
        R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        return np.concatenate([R, (-R @ centre)[:, None]], axis=1)

    poses = np.stack([looking_at_points(a) for a in (0.0, 0.5, 12.0, 80.0, 10.0)])
    registered = np.array([True, True, True, True, False])
    obs_frame = np.repeat(np.arange(5), 200)
    obs_point = np.tile(np.arange(200), 5)
    scores = view_scores(poses, registered, points, obs_frame, obs_point, 3.0, 30.0)
    assert np.allclose(np.diag(scores), 0.0) and np.allclose(scores, scores.T)
    assert scores[0, 2] > 150 and scores[0, 1] < 10 and scores[0, 3] == 0.0
    assert np.all(scores[4] == 0) and np.all(scores[:, 4] == 0)  # unregistered
    assert select_source_views(scores, 2)[0].tolist() == [2, 1]
    assert select_source_views(scores, 2, min_score=10.0)[0].tolist() == [2]
    np.testing.assert_allclose(angle_weight(np.array([1.5, 3, 20, 45, 60]), 3, 30),
                               [0.25, 1, 1, 0.5, 0])  # fmt: skip


def test_small_helpers() -> None:
    assert stereo_factor(288, 384, 192) == 2 and stereo_factor(100, 90, 192) == 1
    img = np.arange(20, dtype=np.float32).reshape(4, 5)
    img[0, 0] = np.nan
    out = block_mean(img, 2)
    assert out.shape == (2, 3) and np.isnan(out[0, 0]) and np.isnan(out[0, 2])
    assert out[1, 0] == np.mean([10, 11, 15, 16])
    sd = np.zeros((1, 2, 2), np.float32)
    sd[0, 0, 0] = 3.0
    sc = np.full_like(sd, 0.9)
    dd = np.full_like(sd, 2.0)
    dd[0, 1, 1] = 0.0
    dc = np.where(dd > 0, 0.4, 0.0).astype(np.float32)
    depth, conf = merge_sparse_dense(sd, sc, dd, dc)
    assert depth.tolist() == [[[3.0, 2.0], [2.0, 0.0]]]
    np.testing.assert_allclose(conf, [[[0.9, 0.4], [0.4, 0.0]]])


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A small room orbit with its exact cameras and depth, and sparse points sampled from that
    depth (each observed by every frame that sees it unoccluded)."""
    import zarr

    from merg3r_flow.io.colmap import read_colmap_model
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("mvs") / "data"
    w, h = 160, 120
    generate(SynthOptions(scene="room", num_frames=12, width=w, height=h, texture_size=256,
                          seed=3, shuffle=False), root)  # fmt: skip
    group = zarr.open_group(str(root / "gt" / "depth.zarr"), mode="r")
    names = list(group.attrs["image_names"])
    truth = np.asarray(group["depth"])
    cams, _ = read_colmap_model(root / "gt")
    row = {n: i for i, n in enumerate(cams.names)}
    order = [row[n] for n in names]
    poses, Ks = np.asarray(cams.cam_from_world)[order], np.asarray(cams.K)[order]
    rng = np.random.default_rng(0)
    points, obs_frame, obs_point = [], [], []
    for i in range(len(names)):
        ys, xs = np.nonzero(truth[i] > 0)
        pick = rng.choice(len(xs), 150, replace=False)
        z = truth[i][ys[pick], xs[pick]]
        cam = np.stack([(xs[pick] - Ks[i, 0, 2]) / Ks[i, 0, 0] * z,
                        (ys[pick] - Ks[i, 1, 2]) / Ks[i, 1, 1] * z, z], 1)  # fmt: skip
        X = (cam - poses[i, :, 3]) @ poses[i, :, :3]
        base = 150 * i
        for j in range(len(names)):
            xc = X @ poses[j, :, :3].T + poses[j, :, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.round(xc[:, 0] / xc[:, 2] * Ks[j, 0, 0] + Ks[j, 0, 2])
                v = np.round(xc[:, 1] / xc[:, 2] * Ks[j, 1, 1] + Ks[j, 1, 2])
            inside = (xc[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            ui, vi = u[inside].astype(int), v[inside].astype(int)
            seen = np.flatnonzero(inside)[np.abs(truth[j][vi, ui] - xc[inside, 2])
                                          < 0.02 * xc[inside, 2]]  # fmt: skip
            obs_frame += [j] * len(seen)
            obs_point += (base + seen).tolist()
        points.append(X)
    t = len(names)
    sparse = SparseInput(
        np.ones(t, bool), poses, Ks, np.zeros(t),
        np.concatenate(points), np.asarray(obs_frame), np.asarray(obs_point),
    )  # fmt: skip
    return {"paths": [root / "images" / n for n in names], "truth": truth, "sparse": sparse,
            "size": (w, h)}  # fmt: skip


@pytest.mark.parametrize(("coarse_to_fine", "min_density"), [(True, 0.2), (False, 0.3)])
def test_dense_depth_of_a_rendered_scene_matches_its_exact_depth(
    rendered: dict, coarse_to_fine: bool, min_density: float
) -> None:
    w, h = rendered["size"]
    t = len(rendered["paths"])
    sizes = np.tile([w, h], (t, 1))
    A = np.tile(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (t, 1, 1))  # prediction grid = images
    messages: list[str] = []
    depth, conf, info = dense_depth_maps(
        rendered["paths"], sizes, A, h, w, rendered["sparse"],
        MvsOptions(enabled=True, coarse_to_fine=coarse_to_fine), messages.append,
    )  # fmt: skip
    truth = rendered["truth"]
    assert depth.shape == conf.shape == (t, h, w) and depth.dtype == np.float32
    assert np.all((depth > 0) == (conf > 0)) and conf.max() <= 1.0
    assert info["dense_frames"] == t and info["dense_grid"] == "160x120"
    assert messages and messages[-1].startswith(f"dense depth: plane sweep {t}/{t}")
    ok = (depth > 0) & (truth > 0)
    rel = np.abs(depth[ok] - truth[ok]) / truth[ok]
    assert ok.mean() > min_density, f"density {ok.mean():.2f}"
    assert np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.8
    # the more confident half is the more accurate
    c = conf[ok]
    assert np.median(rel[c >= np.median(c)]) <= np.median(rel[c < np.median(c)])
    if not coarse_to_fine:
        return
    # a frame without sparse points gets no dense depth; its neighbours still do
    sp = rendered["sparse"]
    keep = sp.obs_frame != 0
    fewer = SparseInput(sp.registered, sp.cam_from_world, sp.K, sp.k1, sp.points,
                        sp.obs_frame[keep], sp.obs_point[keep])  # fmt: skip
    depth0, _, info0 = dense_depth_maps(rendered["paths"], sizes, A, h, w, fewer,
                                        MvsOptions(enabled=True, max_side=80))  # fmt: skip
    assert np.all(depth0[0] == 0) and info0["dense_frames"] == t - 1
    assert info0["dense_grid"] == "80x60"


def test_refinement_band_brackets_the_coarse_depth() -> None:
    from merg3r_flow.mvs.subset import refinement_band

    planes = torch.from_numpy(inverse_depth_planes(1.0, 5.0, 33).astype(np.float32))
    coarse = torch.full((3, 4), 2.0)
    coarse[0, 0] = 0.0
    band = refinement_band(coarse, planes, 7, 5, 7)
    assert band.shape == (7, 5, 7)
    assert bool((band[:, :2, :2] == 0).all())  # the coarse pixel without depth, upsampled
    inv = 1.0 / band[:, 4, 6]
    step = (1.0 - 0.2) / 32
    np.testing.assert_allclose(inv.numpy(), 0.5 + np.linspace(-1.5, 1.5, 7) * step, rtol=1e-5)


def test_sweep_over_a_per_pixel_band_recovers_the_plane() -> None:
    ref = _texture(2)
    z, baseline = 2.5, 0.3
    src = _source_of_plane(ref, z, baseline, 0.0)[None]
    src_from_ref = torch.tensor([[[1, 0, 0, -baseline], [0, 1, 0, 0], [0, 0, 1, 0]]],
                                dtype=torch.float32)  # fmt: skip
    rays = torch.from_numpy(grid_rays(K, 0.0, H, W).astype(np.float32))
    # a band around a guess 3% off, with a hole where the guess is missing
    guess = torch.full((H, W), z * 1.03)
    guess[:, 60:] = 0.0
    inv = 1.0 / guess[None] + torch.linspace(-0.03, 0.03, 13)[:, None, None]
    band = torch.where(guess[None] > 0, 1.0 / inv, 0.0)
    depth, score = sweep(
        torch.from_numpy(ref), torch.from_numpy(src), rays, src_from_ref,
        torch.from_numpy(K[None].astype(np.float32)), torch.zeros(1), band,
    )  # fmt: skip
    inner = depth[4:-4, 14:50]  # the left 9 columns leave the source image
    assert float((inner > 0).float().mean()) > 0.95
    assert float(((inner - z).abs() / z).median()) < 0.005
    assert bool((depth[:, 60:] == 0).all()) and bool((score[:, 60:] == INVALID_NCC).all())


def test_without_the_round_trip_check_every_ncc_winner_is_kept(rendered: dict) -> None:
    w, h = rendered["size"]
    t = len(rendered["paths"])
    sizes = np.tile([w, h], (t, 1))
    A = np.tile(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (t, 1, 1))

    def run(views: int) -> tuple[np.ndarray, np.ndarray]:
        options = MvsOptions(enabled=True, max_side=80, min_consistent_views=views)
        depth, conf, _ = dense_depth_maps(
            rendered["paths"], sizes, A, h, w, rendered["sparse"], options
        )
        return depth, conf

    checked, _ = run(1)
    unchecked, conf = run(0)
    assert np.all(unchecked[checked > 0] == checked[checked > 0])  # the same winners
    assert (unchecked > 0).sum() > (checked > 0).sum()  # and those the check refused
    assert np.all((conf > 0) == (unchecked > 0)) and conf.max() <= 1.0
