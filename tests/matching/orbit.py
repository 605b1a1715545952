"""A hand-made orbit with exact geometry for the track stage's re-check tests: cameras around
points in a unit ball, every point seen by every camera, tracks over all images."""

from __future__ import annotations

import numpy as np

from merg3r_flow.geometry.rotations import so3_exp
from merg3r_flow.results import AlignedImages
from merg3r_flow.tracks import build_tracks

K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])
W, H = 320, 240


def look_at(centre: np.ndarray) -> np.ndarray:
    """[3, 4] cam_from_world of a camera at ``centre`` looking at the origin (OpenCV axes)."""
    z = -centre / np.linalg.norm(centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return np.concatenate([R, (-R @ centre)[:, None]], axis=1)


def orbit(n: int = 8, m: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` cameras on a circle of radius 4 around ``m`` points in a unit ball: cam_from_world
    [n, 3, 4] and points [m, 3] (every point seen by every camera)."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0.0, 1.2, n)
    cams = np.stack([look_at(np.array([4 * np.cos(a), 4 * np.sin(a), 0.5])) for a in ang])
    return cams, rng.uniform(-1.0, 1.0, (m, 3))


def observations(cams: np.ndarray, X: np.ndarray):
    """Tracks over all images (keypoint k of every image is point k) with their pixels, exact
    z-depth and unit confidence, in the graph's observation order."""
    n, m = len(cams), len(X)
    a, b = np.triu_indices(n, 1)
    kp = np.arange(m)
    graph = build_tracks(
        np.repeat(a, m), np.tile(kp, len(a)), np.repeat(b, m), np.tile(kp, len(a)),
        np.ones(len(a) * m),
    )  # fmt: skip
    x_cam = np.einsum("nij,mj->nmi", cams[:, :, :3], X) + cams[:, None, :, 3]
    uv = x_cam @ K.T
    xy = (uv[..., :2] / uv[..., 2:])[graph.image, graph.keypoint]
    z = x_cam[..., 2][graph.image, graph.keypoint]
    return graph, xy, z, np.ones_like(z)


def images_of(cams: np.ndarray) -> AlignedImages:
    n = len(cams)
    return AlignedImages(
        image_ids=np.arange(n, dtype=np.int64), cam_from_world=cams.copy(),
        K=np.repeat(K[None], n, 0), width=np.full(n, W), height=np.full(n, H),
        primary_subset=np.zeros(n, np.int64),
    )  # fmt: skip


def rotated_about_origin(cam: np.ndarray, deg: float) -> np.ndarray:
    """The camera moved rigidly by ``deg`` degrees about the world's vertical through the
    origin (what a subset's mapping does to a view it seats on the wrong part of an orbit)."""
    world_from_moved = so3_exp(np.array([0.0, 0.0, np.radians(deg)]))
    out = cam.copy()
    out[:, :3] = cam[:, :3] @ world_from_moved.T
    return out
