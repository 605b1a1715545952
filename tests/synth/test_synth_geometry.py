"""Ray casting, depth exactness, trajectories and the reference cloud of the synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.synth.dataset import cached_scene
from merg3r_flow.synth.pointcloud import mark_visible, sample_candidates
from merg3r_flow.synth.render import cast, render_view
from merg3r_flow.synth.scene import PathSpec, SceneBuilder
from merg3r_flow.synth.scenes import SCENE_NAMES
from merg3r_flow.synth.trajectories import look_at, make_trajectory

W, H = 64, 48


def _K(width: int = W, height: int = H, fov: float = 60.0) -> np.ndarray:
    f = (width / 2) / np.tan(np.deg2rad(fov) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def _path() -> PathSpec:
    z = np.zeros(3)
    return PathSpec(z, 1.0, (1.0, 1.0), (0.0, 6.28), np.zeros((2, 3)), False, None, 0.0, z, z, z, z)


def _plane_scene():
    b = SceneBuilder(np.random.default_rng(0), texture_size=32)
    # a tilted plane through (0, 5, 0) with unit normal n, large enough to fill the view
    n = np.array([0.0, -1.0, 0.3]) / np.linalg.norm([0.0, -1.0, 0.3])
    u = np.array([1.0, 0.0, 0.0])
    v = np.cross(n, u)
    b.rect([0.0, 5.0, 0.0], u, v, 50.0, 50.0)
    b.sphere([0.5, 3.0, 0.2], 0.4)
    return b.build("test", False, _path(), "orbit"), n


def test_depth_equals_analytic_plane_and_sphere() -> None:
    scene, n = _plane_scene()
    C = np.array([0.2, -1.0, 0.4])
    cam = look_at(C, np.array([-0.3, 5.0, 0.1]), roll=0.1)
    K = _K()
    _, depth = render_view(scene, cam, K, W, H)
    R = cam[:, :3]
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    d_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    d_world = d_cam @ R
    t_plane = ((np.array([0.0, 5.0, 0.0]) - C) @ n) / (d_world @ n)
    # sphere hits (analytic) in front of the plane
    oc = C - np.array([0.5, 3.0, 0.2])
    a = (d_world**2).sum(-1)
    bq = d_world @ oc
    disc = bq**2 - a * (oc @ oc - 0.16)
    t_sph = np.where(disc >= 0, (-bq - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    expected = np.minimum(t_plane, t_sph)
    assert np.isfinite(expected).all()
    assert (disc >= 0).sum() > 20  # the sphere is in view
    np.testing.assert_allclose(depth, expected, rtol=2e-5)


def test_reprojection_lands_on_the_same_surface_point() -> None:
    scene = cached_scene("room", 3, 64)
    cams = make_trajectory(scene, "orbit", 60, np.random.default_rng(0))
    K = _K()
    _, d0 = render_view(scene, cams[0], K, W, H, antialias=False)
    _, d1 = render_view(scene, cams[1], K, W, H, antialias=False)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(W * H)], 1)
    X_cam = (pix @ np.linalg.inv(K).T) * d0.ravel()[:, None]
    R0, t0 = cams[0][:, :3], cams[0][:, 3]
    X = (X_cam - t0) @ R0  # world points of view 0's pixels
    x1 = X @ cams[1][:, :3].T + cams[1][:, 3]
    p1 = x1 @ K.T
    u1, v1 = p1[:, 0] / p1[:, 2], p1[:, 1] / p1[:, 2]
    ui, vi = np.rint(u1).astype(int), np.rint(v1).astype(int)
    ok = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H) & (x1[:, 2] > 0)
    assert ok.mean() > 0.7
    # view 1's own depth at the landing pixel, back-projected, is the same point (within the
    # footprint of a pixel) for the unoccluded majority
    z1 = d1[vi[ok], ui[ok]]
    Y_cam = np.stack(
        [(ui[ok] - K[0, 2]) / K[0, 0], (vi[ok] - K[1, 2]) / K[1, 1], np.ones(ok.sum())], 1
    )
    Y = (Y_cam * z1[:, None] - cams[1][:, 3]) @ cams[1][:, :3]
    err = np.linalg.norm(Y - X[ok], axis=1) / (x1[ok, 2] / K[0, 0])  # in pixels of footprint
    assert np.median(err) < 1.0
    assert (err < 3.0).mean() > 0.85


@pytest.mark.parametrize("name", SCENE_NAMES)
@pytest.mark.parametrize("kind", ["orbit", "walk", "random"])
def test_trajectories_are_valid_poses_clear_of_solids(name: str, kind: str) -> None:
    scene = cached_scene(name, 0, 32)
    cams = make_trajectory(scene, kind, 40, np.random.default_rng(1))
    assert cams.shape == (40, 3, 4)
    R = cams[:, :, :3]
    np.testing.assert_allclose(
        R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    centres = -np.einsum("nji,nj->ni", R, cams[:, :, 3])
    assert not scene.solid_contains(centres, 0.1).any()
    # every camera sees geometry at a sensible distance in front of it
    for cam in cams[::8]:
        _, depth = render_view(scene, cam, _K(24, 18), 24, 18, antialias=False)
        hit = depth > 0
        assert hit.mean() > 0.3
        assert np.median(depth[hit]) > 0.3


def test_reference_cloud_lies_on_surfaces_with_unit_normals() -> None:
    scene = cached_scene("turntable", 0, 32)
    rng = np.random.default_rng(0)
    xyz, normals, rgb = sample_candidates(scene, 4000, rng)
    assert xyz.shape[0] > 3000 and rgb.dtype == np.uint8
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # a ray started 2 cm out along the normal and cast back hits the surface at the point
    step = 0.02
    for p, nrm in zip(xyz[:300], normals[:300], strict=True):
        t, kind, _ = cast(scene, p + step * nrm, (-nrm)[None].astype(np.float32))
        assert kind[0] > 0
        assert abs(t[0] - step) < 1e-4
    # visibility marking keeps points seen by a camera
    cams = make_trajectory(scene, "orbit", 10, np.random.default_rng(0))
    seen = np.zeros(len(xyz), bool)
    for cam in cams:
        mark_visible(scene, xyz, normals, seen, cam, _K(), W, H)
    assert 0.1 < seen.mean() < 0.95


def test_all_scenes_render_textured_images() -> None:
    for name in SCENE_NAMES:
        scene = cached_scene(name, 0, 64)
        cam = make_trajectory(scene, "orbit", 10, np.random.default_rng(0))[0]
        rgb, depth = render_view(scene, cam, _K(96, 72), 96, 72)
        grey = rgb.astype(float).mean(2)
        assert grey.std() > 15, name
        grad = np.abs(np.diff(grey, axis=1)).mean() + np.abs(np.diff(grey, axis=0)).mean()
        assert grad > 4, name  # texture detail, not flat shading
        assert (depth > 0).mean() > 0.5, name
