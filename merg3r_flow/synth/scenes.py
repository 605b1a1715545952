"""The four synthetic scenes: a furnished room, an object on a turntable, a multi-room house and
an outdoor facade. World frame: metres, z up, floor / ground at z = 0.

Each builder is deterministic in its random generator; every large surface gets its own texture.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from merg3r_flow.synth.scene import PathSpec, Scene, SceneBuilder

Z = np.array([0.0, 0.0, 1.0])

SCENE_NAMES: tuple[str, ...] = ("room", "turntable", "house", "facade")


def _wall(
    b: SceneBuilder,
    start: np.ndarray,
    end: np.ndarray,
    inward: np.ndarray,
    height: float,
    panel: float = 2.6,
) -> None:
    """A vertical wall from ``start`` to ``end`` (floor points) facing ``inward``, in panels."""
    length = float(np.linalg.norm(end - start))
    n_panels = max(1, round(length / panel))
    u = np.cross(Z, inward)
    along = (end - start) / length
    if np.dot(u, along) < 0:
        start, end, along = end, start, -along
    for i in range(n_panels):
        a = start + along * length * (i + 0.5) / n_panels
        b.rect(a + Z * height / 2, u, Z, length / n_panels / 2, height / 2)


def _floor_and_ceiling(
    b: SceneBuilder, lo: np.ndarray, hi: np.ndarray, height: float, tiles: int = 1
) -> None:
    """Floor (normal +z) and ceiling (normal -z) over the xy box [lo, hi], tiles^2 each."""
    size = (hi - lo) / tiles
    for i in range(tiles):
        for j in range(tiles):
            c = lo + size * np.array([i + 0.5, j + 0.5])
            b.rect([c[0], c[1], 0.0], [1, 0, 0], [0, 1, 0], size[0] / 2, size[1] / 2)
            b.rect([c[0], c[1], height], [1, 0, 0], [0, -1, 0], size[0] / 2, size[1] / 2)


def _closed_room(b: SceneBuilder, lo: np.ndarray, hi: np.ndarray, height: float) -> None:
    """Four inward-facing walls around the xy rectangle [lo, hi]."""
    (x0, y0), (x1, y1) = lo, hi
    _wall(b, np.array([x0, y0, 0]), np.array([x1, y0, 0]), np.array([0, 1, 0]), height)
    _wall(b, np.array([x0, y1, 0]), np.array([x1, y1, 0]), np.array([0, -1, 0]), height)
    _wall(b, np.array([x0, y0, 0]), np.array([x0, y1, 0]), np.array([1, 0, 0]), height)
    _wall(b, np.array([x1, y0, 0]), np.array([x1, y1, 0]), np.array([-1, 0, 0]), height)


def _furniture_along_walls(
    b: SceneBuilder, lo: np.ndarray, hi: np.ndarray, count: int, depth_max: float
) -> None:
    """``count`` boxes standing against the walls of [lo, hi], at most ``depth_max`` deep."""
    rng = b.rng
    for _ in range(count):
        side = int(rng.integers(4))
        w = rng.uniform(0.5, 1.3)
        d = rng.uniform(0.35, depth_max)
        h = rng.uniform(0.4, 1.9)
        yaw = rng.uniform(-0.15, 0.15)
        if side < 2:
            x = rng.uniform(lo[0] + w / 2 + 0.2, hi[0] - w / 2 - 0.2)
            y = lo[1] + d / 2 + 0.08 if side == 0 else hi[1] - d / 2 - 0.08
            half = [w / 2, d / 2, h / 2]
        else:
            y = rng.uniform(lo[1] + w / 2 + 0.2, hi[1] - w / 2 - 0.2)
            x = lo[0] + d / 2 + 0.08 if side == 2 else hi[0] - d / 2 - 0.08
            half = [d / 2, w / 2, h / 2]
        b.box([x, y, h / 2], half, yaw, scale=(250.0, 500.0))


def room_scene(rng: np.random.Generator, texture_size: int = 512) -> Scene:
    """A furnished rectangular room (about 8 x 6 x 3 m) with a table group in the middle."""
    b = SceneBuilder(rng, texture_size)
    lx, ly, h = rng.uniform(7.0, 9.0), rng.uniform(5.5, 7.0), rng.uniform(2.7, 3.2)
    lo, hi = np.array([-lx / 2, -ly / 2]), np.array([lx / 2, ly / 2])
    _floor_and_ceiling(b, lo, hi, h, tiles=2)
    _closed_room(b, lo, hi, h)
    _furniture_along_walls(b, lo, hi, 6, 0.8)
    table_h = rng.uniform(0.65, 0.8)
    b.box([0, 0, table_h / 2], [0.55, 0.4, table_h / 2], rng.uniform(-np.pi, np.pi))
    b.sphere([0.15, 0.05, table_h + 0.22], 0.22, scale=(400.0, 700.0))
    b.cylinder([-0.25, -0.1, table_h + 0.2], 0.12, 0.2, scale=(400.0, 700.0))
    b.box([0.3, -0.25, table_h + 0.08], [0.1, 0.15, 0.08], rng.uniform(-np.pi, np.pi))
    b.cylinder([lo[0] + 1.2, hi[1] - 1.2, 0.9], 0.15, 0.9)
    radius = min(lx, ly) / 2 - 1.4
    path = PathSpec(
        orbit_center=np.array([0.0, 0.0, table_h + 0.2]),
        orbit_radius=radius,
        orbit_height=(1.3, 1.8),
        orbit_arc=(0.0, 2 * np.pi),
        walk_waypoints=np.array(
            [
                [lo[0] + 1.5, lo[1] + 1.5, 1.6],
                [hi[0] - 1.5, lo[1] + 1.5, 1.6],
                [hi[0] - 1.5, hi[1] - 1.5, 1.6],
                [lo[0] + 1.5, hi[1] - 1.5, 1.6],
            ]
        ),
        walk_closed=True,
        walk_look=None,
        walk_yaw_deg=45.0,
        random_lo=np.array([lo[0] + 0.6, lo[1] + 0.6, 0.8]),
        random_hi=np.array([hi[0] - 0.6, hi[1] - 0.6, h - 0.5]),
        target_lo=np.array([-1.0, -1.0, 0.5]),
        target_hi=np.array([1.0, 1.0, 1.2]),
    )
    return b.build("room", False, path, "orbit")


def turntable_scene(rng: np.random.Generator, texture_size: int = 512) -> Scene:
    """An object made of boxes, spheres and cylinders on a pedestal in a 6 x 6 m room."""
    b = SceneBuilder(rng, texture_size)
    h = 3.0
    lo, hi = np.array([-3.0, -3.0]), np.array([3.0, 3.0])
    _floor_and_ceiling(b, lo, hi, h)
    _closed_room(b, lo, hi, h)
    fine = (500.0, 900.0)
    b.cylinder([0, 0, 0.4], 0.45, 0.4, scale=(300.0, 500.0))
    b.box([0, 0, 0.95], [0.28, 0.2, 0.15], rng.uniform(-np.pi, np.pi), scale=fine, big_face=0.05)
    b.sphere([0.08, 0.04, 1.3], 0.2, scale=fine)
    tilt = np.linalg.qr(np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.3], [0.0, 0.0, 1.0]]))[0]
    b.cylinder([-0.2, -0.12, 1.28], 0.07, 0.2, Q=tilt, scale=fine)
    b.box([0.2, -0.15, 1.18], [0.08, 0.06, 0.08], rng.uniform(-np.pi, np.pi), scale=fine)
    b.sphere([-0.1, 0.2, 1.2], 0.1, scale=fine)
    for k in range(4):
        a = k * np.pi / 2 + 0.4
        b.box([2.5 * np.cos(a), 2.5 * np.sin(a), 0.3], [0.25, 0.25, 0.3], a)
    path = PathSpec(
        orbit_center=np.array([0.0, 0.0, 1.1]),
        orbit_radius=1.6,
        orbit_height=(1.3, 1.9),
        orbit_arc=(0.0, 2 * np.pi),
        walk_waypoints=np.array([[1.7, 0, 1.5], [0, 1.7, 1.6], [-1.7, 0, 1.5], [0, -1.7, 1.6]]),
        walk_closed=True,
        walk_look=None,
        walk_yaw_deg=60.0,
        random_lo=np.array([-2.0, -2.0, 0.6]),
        random_hi=np.array([2.0, 2.0, 2.4]),
        target_lo=np.array([-0.3, -0.3, 0.9]),
        target_hi=np.array([0.3, 0.3, 1.4]),
        margin=0.5,
    )
    return b.build("turntable", False, path, "orbit")


def _house_wall_x(b: SceneBuilder, x: float, y0: float, y1: float, h: float, th: float) -> None:
    """An interior wall at ``x`` from y0 to y1 with a door in the middle (thin boxes)."""
    yd = (y0 + y1) / 2
    for a, c in ((y0 - th, yd - 0.5), (yd + 0.5, y1 + th)):
        b.box([x, (a + c) / 2, h / 2], [th, (c - a) / 2, h / 2 + 0.02])
    b.box([x, yd, (2.1 + h) / 2 + 0.01], [th, 0.5, (h - 2.1) / 2 + 0.01])


def _house_wall_y(b: SceneBuilder, y: float, x0: float, x1: float, h: float, th: float) -> None:
    """An interior wall at ``y`` from x0 to x1 with a door in the middle (thin boxes)."""
    xd = (x0 + x1) / 2
    for a, c in ((x0 - th, xd - 0.5), (xd + 0.5, x1 + th)):
        b.box([(a + c) / 2, y, h / 2], [(c - a) / 2, th, h / 2 + 0.02])
    b.box([xd, y, (2.1 + h) / 2 + 0.01], [0.5, th, (h - 2.1) / 2 + 0.01])


def house_scene(rng: np.random.Generator, texture_size: int = 512) -> Scene:
    """A 2 x 3 grid of rooms (4.5 x 4 m each) joined by doors; the walk loops through all six."""
    b = SceneBuilder(rng, texture_size)
    rx, ry, h, th = 4.5, 4.0, 2.6, 0.06
    for i in range(2):
        for j in range(3):
            lo = np.array([i * rx, j * ry])
            _floor_and_ceiling(b, lo, lo + np.array([rx, ry]), h)
    _closed_room(b, np.array([0.0, 0.0]), np.array([2 * rx, 3 * ry]), h)
    for j in range(3):
        _house_wall_x(b, rx, j * ry, (j + 1) * ry, h, th)
    for i in range(2):
        for j in (1, 2):
            _house_wall_y(b, j * ry, i * rx, (i + 1) * rx, h, th)
    for i in range(2):
        for j in range(3):
            for corner in range(2):
                w, d, hh = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.8), rng.uniform(0.4, 1.6)
                cx = i * rx + (0.15 + w / 2 if (corner + j) % 2 == 0 else rx - 0.15 - w / 2)
                cy = j * ry + (0.15 + d / 2 if corner == 0 else ry - 0.15 - d / 2)
                b.box([cx, cy, hh / 2], [w / 2, d / 2, hh / 2], rng.uniform(-0.1, 0.1))
    cen = {
        (i, j): np.array([(i + 0.5) * rx, (j + 0.5) * ry, 1.6]) for i in range(2) for j in range(3)
    }
    step = 0.8
    way = [
        cen[0, 0], [rx / 2, ry - step, 1.6], [rx / 2, ry + step, 1.6],
        cen[0, 1], [rx / 2, 2 * ry - step, 1.6], [rx / 2, 2 * ry + step, 1.6],
        cen[0, 2], [rx - step, 2.5 * ry, 1.6], [rx + step, 2.5 * ry, 1.6],
        cen[1, 2], [1.5 * rx, 2 * ry + step, 1.6], [1.5 * rx, 2 * ry - step, 1.6],
        cen[1, 1], [1.5 * rx, ry + step, 1.6], [1.5 * rx, ry - step, 1.6],
        cen[1, 0], [rx + step, 0.5 * ry, 1.6], [rx - step, 0.5 * ry, 1.6],
    ]  # fmt: skip
    path = PathSpec(
        orbit_center=np.array([1.5 * rx, 1.5 * ry, 1.0]),
        orbit_radius=1.1,
        orbit_height=(1.4, 1.8),
        orbit_arc=(0.0, 2 * np.pi),
        walk_waypoints=np.array(way, float),
        walk_closed=True,
        walk_look=None,
        walk_yaw_deg=40.0,
        random_lo=np.array([0.4, 0.4, 1.0]),
        random_hi=np.array([2 * rx - 0.4, 3 * ry - 0.4, 2.0]),
        target_lo=np.array([np.nan, np.nan, np.nan]),
        target_hi=np.array([np.nan, np.nan, np.nan]),
    )
    return b.build("house", False, path, "walk")


def facade_scene(rng: np.random.Generator, texture_size: int = 512) -> Scene:
    """An outdoor street: a 24 m building facade with windows, balconies, columns and trees."""
    b = SceneBuilder(rng, texture_size, texels_per_metre=(60.0, 140.0))
    b.rect([0, -10, 0], [1, 0, 0], [0, 1, 0], 40.0, 20.0, scale=(120.0, 200.0))
    for x in (-9.0, -3.0, 3.0, 9.0):  # pavement slabs in front of the building
        b.rect([x, -4.0, 0.01], [1, 0, 0], [0, 1, 0], 3.0, 4.0, scale=(200.0, 350.0))
    b.box([0, 6, 7], [12, 6, 7], scale=(40.0, 80.0))
    panel_w, panel_h = 4.0, 3.5
    for ix in range(6):
        for iz in range(4):
            cx, cz = -12 + panel_w * (ix + 0.5), panel_h * (iz + 0.5)
            b.rect([cx, -0.01, cz], [-1, 0, 0], [0, 0, 1], panel_w / 2, panel_h / 2)
            if iz > 0 or ix % 2 == 0:
                b.box([cx, -0.06, cz + 0.2], [0.65, 0.05, 0.8], scale=(200.0, 400.0))
    for ix in (1, 4):
        for iz in (1, 2):
            b.box([-12 + panel_w * (ix + 1), -0.6, panel_h * iz + 0.1], [1.6, 0.6, 0.1])
    for x in (-10.0, -6.0, 6.0, 10.0):
        b.cylinder([x, -1.0, 1.7], 0.25, 1.7, Q=np.eye(3), scale=(200.0, 400.0))
    b.box([-20.5, 9, 5], [8, 9, 5], scale=(40.0, 80.0))
    b.box([20.5, 4.5, 9], [8, 4.5, 9], scale=(40.0, 80.0))
    for x in (-16.0, -2.0, 14.0):
        b.cylinder([x, -6.5, 1.2], 0.2, 1.2, Q=np.eye(3), scale=(300.0, 500.0))
        b.sphere([x, -6.5, 3.4], 1.3, scale=(150.0, 300.0))
    b.box([8.0, -5.0, 0.25], [1.0, 0.3, 0.25])
    b.box([-8.0, -5.0, 0.25], [1.0, 0.3, 0.25])
    path = PathSpec(
        orbit_center=np.array([0.0, 0.0, 5.0]),
        orbit_radius=13.0,
        orbit_height=(1.7, 4.0),
        orbit_arc=(np.deg2rad(-155.0), np.deg2rad(-25.0)),
        walk_waypoints=np.array(
            [
                [-13, -10, 1.7],
                [0, -10.5, 1.7],
                [13, -10, 1.7],
                [13, -13, 1.7],
                [0, -13.5, 1.7],
                [-13, -13, 1.7],
            ],
            float,
        ),
        walk_closed=True,
        walk_look=np.array([0.0, 1.0, 0.25]),
        walk_yaw_deg=25.0,
        random_lo=np.array([-15.0, -16.0, 1.2]),
        random_hi=np.array([15.0, -3.0, 6.0]),
        target_lo=np.array([-13.0, 0.0, 1.0]),
        target_hi=np.array([13.0, 0.0, 12.0]),
    )
    return b.build("facade", True, path, "walk")


BUILDERS: dict[str, Callable[[np.random.Generator, int], Scene]] = {
    "room": room_scene,
    "turntable": turntable_scene,
    "house": house_scene,
    "facade": facade_scene,
}


def build_scene(name: str, seed: int, texture_size: int = 512) -> Scene:
    """Build scene ``name`` deterministically from ``seed`` (its own random stream)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, SCENE_NAMES.index(name), 1]))
    return BUILDERS[name](rng, texture_size)
