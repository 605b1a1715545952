"""Synthetic bundle-adjustment problems with known truth (tests and benchmarks).

Points are uniform in a ball of radius 1 at the origin; cameras sit on a ring of radius
``ring_radius`` (heights jittered) looking at a jittered target near the origin, all with the
same PINHOLE or SIMPLE_RADIAL intrinsics. A point is observed by a camera when it projects into
the image (with a margin) and, with ``view_angle_deg < 180``, when the camera's azimuth seen
from the point is within that angle of the point's random facing azimuth (tracks then span
about ``view_angle_deg / 180`` of the ring, like surfaces seen from one side). Observations get
Gaussian pixel noise and optional gross outliers. The start is the truth perturbed: rotations
by a random axis-angle of RMS ``rotation_noise_deg``, centres by ``centre_noise`` (ring radii,
RMS), points by ``point_noise`` (RMS), focal lengths by ``exp(N(0, focal_error^2))`` per image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from merg3r_flow.bundle.problem import BAProblem
from merg3r_flow.geometry.rotations import so3_exp


@dataclass(frozen=True)
class SyntheticBA:
    """A problem (the perturbed start) and its truth.

    Attributes:
        problem: the bundle-adjustment input.
        cam_from_world: [N, 3, 4] true poses; K: [N, 3, 3] true intrinsics; k1: [N] true k1.
        points: [P, 3] true points.
        outlier: [M] bool, the observation is a gross outlier.
    """

    problem: BAProblem
    cam_from_world: np.ndarray
    K: np.ndarray
    k1: np.ndarray
    points: np.ndarray
    outlier: np.ndarray


def _look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """[3, 3] cam_from_world rotation of a camera at ``centre`` looking at ``target``
    (OpenCV axes: z forward, y down)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def synthetic_problem(
    num_cameras: int = 20,
    num_points: int = 1000,
    *,
    width: int = 640,
    height: int = 480,
    focal: float = 500.0,
    k1: float = 0.0,
    ring_radius: float = 4.0,
    noise_px: float = 0.5,
    outlier_fraction: float = 0.0,
    rotation_noise_deg: float = 0.5,
    centre_noise: float = 0.01,
    point_noise: float = 0.01,
    focal_error: float = 0.03,
    confidence: tuple[float, float] = (0.5, 1.0),
    view_angle_deg: float = 180.0,
    seed: int = 0,
) -> SyntheticBA:
    """A random problem (see the module docstring); observations are sorted by point.

    Args:
        num_cameras, num_points: sizes.
        width, height, focal, k1: the true intrinsics (principal point at the image centre).
        ring_radius: camera distance to the origin.
        noise_px: std of the pixel noise per axis.
        outlier_fraction: share of observations replaced by uniform random pixels.
        rotation_noise_deg, centre_noise, point_noise, focal_error: start perturbations.
        confidence: range of the uniform random track confidences.
        view_angle_deg: largest azimuth difference between a point's facing direction and
            its observing cameras (180: no limit).
        seed: random seed.
    """
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(num_points, 3))
    pts *= (rng.uniform(size=num_points) ** (1 / 3) / np.linalg.norm(pts, axis=1))[:, None]
    angles = 2 * np.pi * (np.arange(num_cameras) + rng.uniform(-0.3, 0.3, num_cameras))
    angles /= num_cameras
    centres = np.stack(
        [ring_radius * np.cos(angles), ring_radius * np.sin(angles),
         rng.uniform(-0.3, 0.3, num_cameras) * ring_radius], axis=1,
    )  # fmt: skip
    up = np.array([0.0, 0.0, 1.0])
    poses = np.zeros((num_cameras, 3, 4))
    for i, c in enumerate(centres):
        R = _look_at(c, rng.normal(scale=0.2, size=3), up)
        poses[i] = np.concatenate([R, (-R @ c)[:, None]], axis=1)
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    Ks = np.repeat(K[None], num_cameras, axis=0)

    facing = np.random.default_rng((seed, 1)).uniform(-np.pi, np.pi, num_points)  # own stream
    cams, pids, xys = [], [], []
    margin = 2.0
    for i in range(num_cameras):
        x_cam = pts @ poses[i, :, :3].T + poses[i, :, 3]
        z = x_cam[:, 2]
        xy = x_cam[:, :2] / z[:, None]
        xy = xy * (1 + k1 * np.sum(xy * xy, axis=1))[:, None]
        uv = xy * focal + K[:2, 2]
        ok = (z > 0.1) & (uv[:, 0] > margin) & (uv[:, 0] < width - 1 - margin)
        ok &= (uv[:, 1] > margin) & (uv[:, 1] < height - 1 - margin)
        if view_angle_deg < 180.0:
            to_cam = centres[i] - pts
            diff = np.arctan2(to_cam[:, 1], to_cam[:, 0]) - facing
            ok &= np.abs((diff + np.pi) % (2 * np.pi) - np.pi) < np.radians(view_angle_deg)
        idx = np.flatnonzero(ok)
        cams.append(np.full(len(idx), i, np.int64))
        pids.append(idx)
        xys.append(uv[idx])
    cam = np.concatenate(cams)
    pid = np.concatenate(pids)
    xy = np.concatenate(xys) + rng.normal(scale=noise_px, size=(len(cam), 2))
    outlier = rng.uniform(size=len(cam)) < outlier_fraction
    xy[outlier] = rng.uniform([0, 0], [width - 1, height - 1], size=(int(outlier.sum()), 2))
    order = np.lexsort((cam, pid))
    cam, pid, xy, outlier = cam[order], pid[order], xy[order], outlier[order]

    sigma_r = np.radians(rotation_noise_deg) / np.sqrt(3)
    R0 = so3_exp(rng.normal(scale=sigma_r, size=(num_cameras, 3))) @ poses[:, :, :3]
    C0 = centres + rng.normal(scale=centre_noise * ring_radius / np.sqrt(3),
                              size=centres.shape)  # fmt: skip
    start = np.concatenate([R0, -np.einsum("nij,nj->ni", R0, C0)[:, :, None]], axis=2)
    K0 = Ks.copy()
    scale = np.exp(rng.normal(scale=focal_error, size=num_cameras))
    K0[:, 0, 0] *= scale
    K0[:, 1, 1] *= scale
    problem = BAProblem(
        cam_from_world=start,
        K=K0,
        k1=np.zeros(num_cameras),
        width=np.full(num_cameras, width, np.int64),
        height=np.full(num_cameras, height, np.int64),
        points=pts + rng.normal(scale=point_noise / np.sqrt(3), size=pts.shape),
        point_weight=rng.uniform(*confidence, size=num_points),
        obs_camera=cam,
        obs_point=pid,
        obs_xy=xy,
    )
    return SyntheticBA(problem, poses, Ks, np.full(num_cameras, k1), pts, outlier)


def pose_errors(cam_from_world: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(RMS rotation error in degrees, RMS centre error in truth units) of poses [N, 3, 4]
    after the Sim(3) that best maps their centres onto the true centres."""
    from merg3r_flow.geometry.rotations import relative_rotation_angle
    from merg3r_flow.geometry.sim3 import transform_poses, umeyama

    def centres(P: np.ndarray) -> np.ndarray:
        return -np.einsum("nji,nj->ni", P[:, :, :3], P[:, :, 3])

    sim = umeyama(centres(cam_from_world), centres(truth))
    aligned = transform_poses(cam_from_world, sim)
    rot = np.degrees(relative_rotation_angle(aligned[:, :, :3], truth[:, :, :3]))
    d = np.linalg.norm(centres(aligned) - centres(truth), axis=1)
    return float(np.sqrt(np.mean(rot**2))), float(np.sqrt(np.mean(d**2)))
