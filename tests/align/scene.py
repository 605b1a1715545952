"""Small analytic scenes for the align tests: planes rendered exactly into depth maps."""

from __future__ import annotations

import numpy as np

from merg3r_flow.align.views import SubsetView
from merg3r_flow.backends.base import affine3, resize_crop_affine
from merg3r_flow.geometry.rotations import rotation_about_axis
from merg3r_flow.geometry.sim3 import Sim3, transform_poses

# planes n . x = d (world frame): a floor and two walls in front of the cameras
PLANES = [
    (np.array([0.0, -1.0, 0.0]), -1.5),  # floor y = 1.5 (OpenCV: y down)
    (np.array([0.0, 0.0, 1.0]), 6.0),  # back wall z = 6
    (np.array([1.0, 0.0, 0.3]) / np.linalg.norm([1.0, 0.0, 0.3]), 3.0),  # slanted side wall
]


def random_sim3(rng: np.random.Generator, scale_range: tuple[float, float] = (0.3, 3.0)) -> Sim3:
    """A random similarity with a log-uniform scale."""
    axis = rng.normal(size=3)
    R = rotation_about_axis(axis, float(rng.uniform(0.2, 3.0)))
    s = float(np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1]))))
    return s, R, rng.normal(size=3) * 2.0


def orbit_cameras(n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 3, 4] cam_from_world looking roughly along +z from around the origin."""
    out = np.zeros((n, 3, 4))
    for i in range(n):
        yaw = rng.uniform(-0.35, 0.35)
        pitch = rng.uniform(-0.15, 0.15)
        R = rotation_about_axis([0, 1, 0], yaw) @ rotation_about_axis([1, 0, 0], pitch)
        C = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.4, 0.4), rng.uniform(-1.0, 0.5)])
        out[i, :, :3] = R
        out[i, :, 3] = -R @ C
    return out


def render_depth(K: np.ndarray, cam_from_world: np.ndarray, h: int, w: int) -> np.ndarray:
    """[h, w] exact z-depth of the nearest plane in front of the camera (0 = none)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))  # z = 1 rays
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    C = -R.T @ t
    dirs = R.T @ rays  # world direction per unit z-depth
    best = np.full(u.size, np.inf)
    for n, d in PLANES:
        denom = n @ dirs
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (d - n @ C) / denom
        z = np.where((z > 0.05) & np.isfinite(z), z, np.inf)
        best = np.minimum(best, z)
    best[~np.isfinite(best)] = 0.0
    return best.reshape(h, w)


def make_view(
    subset_id: int,
    image_ids: np.ndarray,
    cam_from_world: np.ndarray,
    K_orig: np.ndarray,
    size: tuple[int, int],
    pred_scale: float,
    subset_from_world: Sim3,
    *,
    crop: tuple[float, float] = (0.0, 0.0),
    registered: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
) -> SubsetView:
    """A SubsetView of the plane scene seen by ``cam_from_world`` [T, 3, 4] (world frame),
    expressed in the frame ``subset_from_world``, predicted at ``pred_scale`` x original size
    (then cropped by ``crop`` prediction px). Confidence is 1 unless given [T, h, w]."""
    W, H = size
    w = round(W * pred_scale - 2 * crop[0])
    h = round(H * pred_scale - 2 * crop[1])
    A = resize_crop_affine(pred_scale, pred_scale, crop[0], crop[1])
    Kp = affine3(A) @ K_orig
    T = len(image_ids)
    depth = np.stack([render_depth(Kp, cam_from_world[i], h, w) for i in range(T)])
    depth *= subset_from_world[0]
    conf = (depth > 0).astype(np.float64) if confidence is None else confidence * (depth > 0)
    reg = np.ones(T, bool) if registered is None else registered
    depth[~reg] = 0
    conf[~reg] = 0
    return SubsetView(
        subset_id=subset_id,
        image_ids=np.asarray(image_ids),
        cam_from_world=transform_poses(cam_from_world, subset_from_world),
        K=np.repeat(Kp[None], T, axis=0),
        pred_from_orig=np.repeat(A[None], T, axis=0),
        original_size=np.tile([W, H], (T, 1)),
        depth=depth.astype(np.float32),
        confidence=conf.astype(np.float32),
        registered=reg,
        K_original=np.repeat(K_orig[None], T, axis=0),
    )


def intrinsics(W: int, H: int, f: float) -> np.ndarray:
    """[3, 3] pinhole with the principal point at the image centre (OpenCV centres)."""
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
