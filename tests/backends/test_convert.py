"""Known-answer tests of the pure conversion layer of the neural backends."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from merg3r_flow.backends import convert
from merg3r_flow.backends.base import affine3, intrinsics_to_original
from merg3r_flow.backends.neural_common import place_on_canvas

K_ORIG = np.array([[150.0, 0.0, 81.0], [0.0, 140.0, 57.0], [0.0, 0.0, 1.0]])


# --- preprocessing geometry ---------------------------------------------------------------


def test_vggt_layouts_known_answers() -> None:
    la = convert.vggt_frame_layout(160, 120, "crop")
    assert (la.resized_size, la.canvas_size, la.offset) == ((518, 392), (518, 392), (0, 0))
    # tall image: height 336 > 252 is centre-cropped by (336 - 252) // 2 = 42 rows
    la = convert.vggt_frame_layout(120, 160, "crop", image_size=252)
    assert (la.resized_size, la.canvas_size, la.offset) == ((252, 336), (252, 252), (0, -42))
    np.testing.assert_allclose(
        la.pred_from_orig, [[2.1, 0, 0.55], [0, 2.1, 0.55 - 42.0]], atol=1e-12
    )
    la = convert.vggt_frame_layout(160, 120, "pad", image_size=252)
    assert (la.resized_size, la.canvas_size, la.offset) == ((252, 196), (252, 252), (0, 28))
    # Python rounds 13.5 to 14: width 14 * 14 = 196, padded by 28 on the left
    la = convert.vggt_frame_layout(120, 160, "pad", image_size=252)
    assert (la.resized_size, la.canvas_size, la.offset) == ((196, 252), (252, 252), (28, 0))
    with pytest.raises(ValueError):
        convert.vggt_frame_layout(160, 120, "stretch")  # type: ignore[arg-type]


def test_pi3_target_size_known_answers() -> None:
    assert convert.pi3_target_size(160, 120) == (574, 434)
    assert convert.pi3_target_size(160, 120, pixel_limit=20000) == (168, 112)
    for w, h in [(1920, 1080), (1080, 1920), (4000, 3000), (640, 480)]:
        tw, th = convert.pi3_target_size(w, h)
        assert tw % 14 == 0 and th % 14 == 0 and tw * th <= convert.PI3_PIXEL_LIMIT
        assert abs(tw / th - w / h) < 0.1


def test_batch_layouts_centres_smaller_frames() -> None:
    a = convert.vggt_frame_layout(160, 120, "crop", image_size=252)  # 252 x 196
    b = convert.vggt_frame_layout(120, 160, "crop", image_size=252)  # 252 x 252
    out = convert.batch_layouts([a, b])
    assert out[0].canvas_size == out[1].canvas_size == (252, 252)
    assert out[0].offset == (0, 28) and out[1].offset == b.offset


@pytest.mark.parametrize(
    "layout",
    [
        convert.vggt_frame_layout(120, 160, "crop", image_size=252),
        convert.vggt_frame_layout(160, 120, "pad", image_size=252),
        convert.vggt_frame_layout(160, 120, "crop", image_size=98),
        convert.pi3_frame_layout(160, 120, (84, 56)),
    ],
)
def test_pred_from_orig_matches_a_real_resize_and_crop(layout: convert.FrameLayout) -> None:
    """Resize a linear ramp image with PIL and place it on the canvas: each prediction pixel's
    value is the original coordinate that ``pred_from_orig`` maps onto it."""
    w, h = layout.orig_size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    canvases = []
    for ramp in (xx, yy):
        resized = np.asarray(
            Image.fromarray(ramp, mode="F").resize(layout.resized_size, Image.Resampling.BICUBIC)
        )
        canvases.append(place_on_canvas(np.repeat(resized[..., None], 3, -1), layout, -1.0))
    A = layout.pred_from_orig
    cw, ch = layout.canvas_size
    yp, xp = np.mgrid[0:ch, 0:cw].astype(np.float64)
    xo = (xp - A[0, 2]) / A[0, 0]
    yo = (yp - A[1, 2]) / A[1, 1]
    inside = (xo > 3) & (xo < w - 4) & (yo > 3) & (yo < h - 4)  # away from border effects
    assert inside.sum() > 1000
    # bicubic taps reproduce a ramp to ~0.01 px; a pixel-corner convention would be off by
    # (1 - s) / 2 >= 0.19 px for these scales
    np.testing.assert_allclose(canvases[0][..., 0][inside], xo[inside], atol=0.02)
    np.testing.assert_allclose(canvases[1][..., 0][inside], yo[inside], atol=0.02)
    naive = (xp - layout.offset[0]) / A[0, 0]
    assert np.abs(canvases[0][..., 0][inside] - naive[inside]).max() > 0.1
    mask = convert.content_mask((ch, cw), A, layout.orig_size)
    assert np.all(canvases[0][..., 0][~mask] == -1.0)  # padding exactly outside the content
    assert np.all(canvases[0][..., 0][mask] > -0.5)


def test_content_mask_of_pad_mode() -> None:
    la = convert.vggt_frame_layout(160, 120, "pad", image_size=252)
    mask = convert.content_mask((252, 252), la.pred_from_orig, la.orig_size)
    rows = np.flatnonzero(mask.any(axis=1))
    assert rows[0] == 28 and rows[-1] == 28 + 196 - 1 and mask[28:224].all()


def test_intrinsics_through_resize_and_crop_project_a_known_scene() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform([-2, -1.5, 3], [2, 1.5, 6], (500, 3))
    uv_orig = (K_ORIG @ (pts / pts[:, 2:]).T).T[:, :2]
    for layout in (
        convert.vggt_frame_layout(160, 120, "crop", image_size=252),
        convert.vggt_frame_layout(120, 160, "crop", image_size=252),
        convert.vggt_frame_layout(160, 120, "pad", image_size=252),
    ):
        A = layout.pred_from_orig
        K_pred = affine3(A) @ K_ORIG
        uv_pred = (K_pred @ (pts / pts[:, 2:]).T).T[:, :2]
        np.testing.assert_allclose(uv_pred, uv_orig @ A[:, :2].T + A[:, 2], atol=1e-9)
        np.testing.assert_allclose(intrinsics_to_original(K_pred, A), K_ORIG, atol=1e-9)


# --- poses ----------------------------------------------------------------------------------


def test_cam_to_world_inversion() -> None:
    rng = np.random.default_rng(1)
    R = Rotation.random(20, random_state=2).as_matrix()
    t = rng.normal(size=(20, 3))
    c2w = np.tile(np.eye(4), (20, 1, 1))
    c2w[:, :3, :3], c2w[:, :3, 3] = R, t
    cfw = convert.cam_from_world_from_cam_to_world(c2w)
    assert cfw.shape == (20, 3, 4)
    # the camera centre (t) maps to the camera origin; a point maps as inv(c2w) does
    np.testing.assert_allclose(cfw[..., :3] @ t[..., None] + cfw[..., 3:], 0, atol=1e-12)
    X = rng.normal(size=(20, 3))
    expected = (np.linalg.inv(c2w) @ np.concatenate([X, np.ones((20, 1))], 1)[..., None])[..., 0]
    got = (cfw[..., :3] @ X[..., None])[..., 0] + cfw[..., 3]
    np.testing.assert_allclose(got, expected[:, :3], atol=1e-12)
    np.testing.assert_allclose(convert.cam_from_world_from_cam_to_world(c2w[:, :3]), cfw)


def test_quaternion_convention_is_xyzw() -> None:
    rot = Rotation.random(50, random_state=3)
    q = rot.as_quat()  # SciPy: (x, y, z, w)
    np.testing.assert_allclose(convert.quat_xyzw_to_matrix(q), rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(convert.quat_xyzw_to_matrix(-3 * q), rot.as_matrix(), atol=1e-12)
    # a rotation about z by 90 degrees, written out by hand
    Rz = convert.quat_xyzw_to_matrix(np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]))
    np.testing.assert_allclose(Rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_vggt_pose_encoding_decodes_known_cameras() -> None:
    rot = Rotation.random(4, random_state=4)
    t = np.random.default_rng(5).normal(size=(4, 3))
    H, W = 196, 252
    fx, fy = np.array([200.0, 250, 300, 180]), np.array([210.0, 240, 310, 170])
    enc = np.concatenate(
        [
            t,
            rot.as_quat(),
            (2 * np.arctan((H / 2) / fy))[:, None],
            (2 * np.arctan((W / 2) / fx))[:, None],
        ],
        axis=1,
    )[None]
    cfw, K = convert.vggt_pose_encoding_to_cameras(enc, (H, W))
    assert cfw.shape == (1, 4, 3, 4) and K.shape == (1, 4, 3, 3)
    np.testing.assert_allclose(cfw[0, :, :, :3], rot.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(cfw[0, :, :, 3], t, atol=1e-12)
    np.testing.assert_allclose(K[0, :, 0, 0], fx, rtol=1e-12)
    np.testing.assert_allclose(K[0, :, 1, 1], fy, rtol=1e-12)
    np.testing.assert_allclose(K[0, :, 0, 2], W / 2)
    np.testing.assert_allclose(K[0, :, 1, 2], H / 2)
    _, Kc = convert.vggt_pose_encoding_to_cameras(enc, (H, W), "centre")
    np.testing.assert_allclose(Kc[0, :, :2, 2], [[(W - 1) / 2, (H - 1) / 2]] * 4)
    with pytest.raises(ValueError):
        convert.vggt_pose_encoding_to_cameras(enc[..., :8], (H, W))


# --- intrinsics and depth from local points -------------------------------------------------


def _local_points(K: np.ndarray, depth: np.ndarray) -> np.ndarray:
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], -1)


def test_intrinsics_from_noiseless_local_points() -> None:
    h, w = 56, 84
    rng = np.random.default_rng(6)
    depth = rng.uniform(1, 5, (h, w))
    K_free = np.array([[90.0, 0, 45.2], [0, 80.0, 25.1], [0, 0, 1]])
    K_centre = np.array([[90.0, 0, (w - 1) / 2], [0, 80.0, (h - 1) / 2], [0, 0, 1]])
    K_shared = np.array([[85.0, 0, (w - 1) / 2], [0, 85.0, (h - 1) / 2], [0, 0, 1]])
    pts = np.stack([_local_points(K_free, depth), _local_points(K_centre, depth)])
    got = convert.intrinsics_from_local_points(pts, estimate_principal_point=True)
    np.testing.assert_allclose(got, np.stack([K_free, K_centre]), atol=1e-8)
    got = convert.intrinsics_from_local_points(pts[1:])
    np.testing.assert_allclose(got[0], K_centre, atol=1e-8)
    got = convert.intrinsics_from_local_points(_local_points(K_shared, depth)[None],
                                               shared_focal=True)  # fmt: skip
    np.testing.assert_allclose(got[0], K_shared, atol=1e-8)
    np.testing.assert_allclose(convert.depth_from_local_points(pts[0]), depth, rtol=1e-6)


def test_intrinsics_from_noisy_local_points_with_outliers() -> None:
    h, w = 70, 98
    rng = np.random.default_rng(7)
    K = np.array([[100.0, 0, 50.0], [0, 95.0, 33.0], [0, 0, 1]])
    depth = rng.uniform(1, 5, (h, w))
    pts = _local_points(K, depth)
    pts[..., :2] += rng.normal(0, 0.002, (h, w, 2)) * depth[..., None]  # ~0.2 px noise
    bad = rng.random((h, w)) < 0.15
    pts[bad] = rng.normal(0, 3, (int(bad.sum()), 3))  # garbage, including Z <= 0
    pts[0, :5] = np.nan
    weights = np.ones((h, w))
    weights[1, :] = 0.0
    got = convert.intrinsics_from_local_points(
        pts[None], weights[None], estimate_principal_point=True
    )[0]
    np.testing.assert_allclose(got, K, atol=0.1)
    plain = convert.intrinsics_from_local_points(
        pts[None], estimate_principal_point=True, robust_iterations=0
    )[0]
    assert np.abs(plain - K).max() > 10 * np.abs(got - K).max()  # the trimming matters


def test_intrinsics_need_enough_points() -> None:
    pts = np.full((1, 8, 8, 3), np.nan)
    pts[0, 0, :3] = [0.1, 0.1, 1.0]
    assert np.all(np.isnan(convert.intrinsics_from_local_points(pts)))
    with pytest.raises(ValueError):
        convert.intrinsics_from_local_points(pts[0])


# --- confidence and final clean-up ----------------------------------------------------------


def test_confidence_normalisation() -> None:
    x = np.array([-5.0, 0.0, 2.0])
    np.testing.assert_allclose(convert.vggt_confidence(1 + np.exp(x)), np.exp(x), rtol=1e-6)
    np.testing.assert_array_equal(convert.vggt_confidence(np.array([0.5, np.nan, np.inf])), 0)
    np.testing.assert_allclose(convert.pi3_confidence(x), 1 / (1 + np.exp(-x)), rtol=1e-6)
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        p = convert.pi3_confidence(np.array([-1000.0, 1000.0, np.nan]))
    np.testing.assert_array_equal(p, [0.0, 1.0, 0.0])


def test_finalize_frames_enforces_the_conventions() -> None:
    t, h, w = 3, 4, 5
    P = np.tile(np.eye(3, 4), (t, 1, 1))
    K = np.tile(np.diag([50.0, 50.0, 1.0]), (t, 1, 1))
    P[1, 0, 0] = np.nan  # frame 1 has no pose
    depth = np.full((t, h, w), 2.0)
    depth[0, 0, 0] = -1.0
    depth[0, 0, 1] = np.nan
    conf = np.full((t, h, w), 0.5)
    conf[0, 1, 0] = 0.05
    conf[2] = 0.0  # frame 2 has no estimate anywhere
    valid = np.ones((h, w), bool)
    valid[3] = False
    P2, K2, d, c, reg = convert.finalize_frames(P, K, depth, conf, valid, min_confidence=0.1)
    np.testing.assert_array_equal(reg, [True, False, False])
    assert np.isnan(P2[1]).all() and np.isnan(K2[2]).all() and np.isfinite(P2[0]).all()
    assert d.dtype == np.float32 and c.dtype == np.float32
    none = (d == 0) | (c == 0)
    assert np.array_equal(d == 0, c == 0)
    expected_none = np.ones((t, h, w), bool)
    expected_none[0] = ~valid
    expected_none[0, 0, :2] = True
    expected_none[0, 1, 0] = True
    np.testing.assert_array_equal(none, expected_none)
    np.testing.assert_allclose(d[0][~expected_none[0]], 2.0)
