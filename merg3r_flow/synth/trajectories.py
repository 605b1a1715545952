"""Camera trajectories through a scene: orbit, walk-through and random unordered views.

All functions return ``cam_from_world`` [N, 3, 4] float64 (OpenCV axes: x right, y down,
z forward; world z up, metres), in video order.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.synth.scene import Scene

UP = np.array([0.0, 0.0, 1.0])


def look_at(center: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """[3, 4] cam_from_world of a camera at ``center`` looking at ``target``, world z up.

    ``roll`` (radians) rotates the camera about its optical axis.
    """
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, UP)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        x, y = c * x + s * y, -s * x + c * y
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ center)[:, None]], axis=1)


def orbit(scene: Scene, n: int, rng: np.random.Generator) -> np.ndarray:
    """Cameras on the scene's orbit circle looking at its centre, with a slow height wave.

    A full-turn arc is one closed loop; a partial arc is travelled out and back.
    """
    p = scene.path
    a0, a1 = p.orbit_arc
    s = np.arange(n) / n
    full = abs((a1 - a0) - 2 * np.pi) < 1e-9
    phase = s if full else 1.0 - np.abs(1.0 - 2.0 * s)
    ang = a0 + (a1 - a0) * phase + rng.uniform(0, 2 * np.pi) * full
    lo, hi = p.orbit_height
    z = lo + (hi - lo) * (0.5 + 0.5 * np.sin(2 * np.pi * 2 * s))
    r = p.orbit_radius * (1.0 + 0.05 * np.sin(2 * np.pi * 3 * s))
    centers = p.orbit_center + np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros(n)], axis=1)
    centers[:, 2] = z
    jitter = rng.normal(0.0, 0.05, (n, 3))
    return np.stack([look_at(c, p.orbit_center + j) for c, j in zip(centers, jitter, strict=True)])


def _catmull_rom(points: np.ndarray, closed: bool, samples_per_segment: int) -> np.ndarray:
    """Dense points [S, 3] of a centripetal-free (uniform) Catmull-Rom spline through ``points``."""
    pts = np.asarray(points, float)
    if closed:
        ext = np.concatenate([pts[-1:], pts, pts[:2]])
        segs = len(pts)
    else:
        ext = np.concatenate([pts[:1], pts, pts[-1:]])
        segs = len(pts) - 1
    u = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)[:, None]
    out = []
    for i in range(segs):
        p0, p1, p2, p3 = ext[i], ext[i + 1], ext[i + 2], ext[i + 3]
        out.append(
            0.5
            * (
                2 * p1
                + (-p0 + p2) * u
                + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u**2
                + (-p0 + 3 * p1 - 3 * p2 + p3) * u**3
            )
        )
    if not closed:
        out.append(pts[-1:])
    return np.concatenate(out)


def walk(scene: Scene, n: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth walk through the scene's waypoints at constant speed, with a sideways head sway.

    Closed walks return to the start (a loop). Cameras look along the path, or towards the
    scene's fixed ``walk_look`` direction, turned by the sway.
    """
    p = scene.path
    dense = _catmull_rom(p.walk_waypoints, p.walk_closed, 200)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1] + (np.linalg.norm(dense[0] - dense[-1]) if p.walk_closed else 0.0)
    s = np.arange(n) * total / (n if p.walk_closed else max(n - 1, 1))
    s = np.minimum(s, arc[-1])
    centers = np.stack([np.interp(s, arc, dense[:, k]) for k in range(3)], axis=1)
    ahead = np.stack(
        [np.interp(np.minimum(s + 0.3, arc[-1]), arc, dense[:, k]) for k in range(3)], 1
    )
    sway_period = rng.uniform(3.0, 5.0)
    sway = np.deg2rad(p.walk_yaw_deg) * np.sin(2 * np.pi * s / sway_period + rng.uniform(0, 6.3))
    cams = []
    for i in range(n):
        if p.walk_look is not None:
            f = np.asarray(p.walk_look, float)
        else:
            f = ahead[i] - centers[i]
            if np.linalg.norm(f[:2]) < 1e-6:
                f = centers[i] - centers[max(i - 1, 0)]
            f = np.array([f[0], f[1], -0.12 * np.linalg.norm(f[:2])])
        c, si = np.cos(sway[i]), np.sin(sway[i])
        f = np.array([c * f[0] - si * f[1], si * f[0] + c * f[1], f[2]])
        cams.append(look_at(centers[i], centers[i] + f))
    return np.stack(cams)


def random_views(scene: Scene, n: int, rng: np.random.Generator) -> np.ndarray:
    """Independent random views: centres uniform in the scene's free region (clear of solids),
    looking at a random target in its target box (or a random direction if it has none)."""
    p = scene.path
    cams: list[np.ndarray] = []
    has_targets = bool(np.all(np.isfinite(p.target_lo)))
    while len(cams) < n:
        m = 4 * (n - len(cams)) + 16
        c = rng.uniform(p.random_lo, p.random_hi, (m, 3))
        c = c[~scene.solid_contains(c, p.margin)]
        for ci in c:
            if has_targets:
                target = rng.uniform(p.target_lo, p.target_hi)
                if np.linalg.norm(target - ci) < 0.8:
                    continue
            else:
                yaw = rng.uniform(-np.pi, np.pi)
                pitch = rng.uniform(-0.35, 0.2)
                target = ci + np.array(
                    [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)]
                )
            cams.append(look_at(ci, target, roll=rng.normal(0.0, 0.08)))
            if len(cams) == n:
                break
    return np.stack(cams)


TRAJECTORIES = {"orbit": orbit, "walk": walk, "random": random_views}


def make_trajectory(scene: Scene, kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` cameras [n, 3, 4] of trajectory ``kind`` ("orbit", "walk" or "random")."""
    return TRAJECTORIES[kind](scene, n, rng)
