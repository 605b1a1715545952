"""CPU ray-cast rendering of a ``Scene`` into an RGB image and an exact z-depth map.

Rays are generated per pixel with the OpenCV pixel-centre convention (the top-left pixel centre is
(0, 0)); the direction of pixel (u, v) in the camera frame is ``K^-1 [u, v, 1]`` (camera z = 1),
so the ray parameter of a hit is its z-depth. Colour is the mean of a centre sample and four
rotated-grid sub-pixel samples (anti-aliasing); depth comes from the centre sample only, so it
is exact at pixel centres.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.synth.scene import Scene
from merg3r_flow.synth.textures import sample_surfaces

#: sub-pixel sample offsets (pixels): the centre first, then a rotated grid.
AA_OFFSETS = np.array(
    [[0.0, 0.0], [-0.125, -0.375], [0.375, -0.125], [0.125, 0.375], [-0.375, 0.125]]
)
#: rays cast per batch (bounds temporary memory to ~100 MB).
CHUNK = 32768


def camera_rays(
    cam_from_world: np.ndarray, K: np.ndarray, width: int, height: int, offset: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """World rays of all pixels of one camera.

    Args:
        cam_from_world: [3, 4] world-to-camera transform.
        K: [3, 3] intrinsics (pixels, OpenCV centres).
        width, height: image size in pixels.
        offset: sub-pixel (du, dv) added to every pixel centre.

    Returns:
        origin [3] float64 (camera centre, world) and directions [H*W, 3] float32 (row-major
        pixels), scaled so that their camera-frame z is 1.
    """
    R = cam_from_world[:, :3]
    origin = -R.T @ cam_from_world[:, 3]
    u = np.arange(width, dtype=np.float64) + offset[0]
    v = np.arange(height, dtype=np.float64) + offset[1]
    uu, vv = np.meshgrid(u, v)
    x = (uu - K[0, 2] - K[0, 1] * (vv - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (vv - K[1, 2]) / K[1, 1]
    d_cam = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1)
    return origin, (d_cam @ R).astype(np.float32)


def cast(scene: Scene, origin: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, ...]:
    """Nearest hits of rays ``origin + t * D``.

    Returns:
        t [M] float32 (inf for a miss), kind [M] int8 (0 miss, 1 rect, 2 box, 3 sphere,
        4 cylinder), index [M] int64 within that batch.
    """
    M = D.shape[0]
    t = np.full(M, np.inf, np.float32)
    kind = np.zeros(M, np.int8)
    index = np.zeros(M, np.int64)
    for kid, batch in enumerate(scene.batches(), start=1):
        if len(batch) == 0:
            continue
        for s in range(0, M, CHUNK):
            tb, kb = batch.intersect(origin, D[s : s + CHUNK])
            better = tb < t[s : s + CHUNK]
            t[s : s + CHUNK][better] = tb[better]
            kind[s : s + CHUNK][better] = kid
            index[s : s + CHUNK][better] = kb[better]
    return t, kind, index


def hit_info(
    scene: Scene,
    origin: np.ndarray,
    D: np.ndarray,
    t: np.ndarray,
    kind: np.ndarray,
    index: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normals [M, 3] (world, unit, zero for misses), surface ids [M] (-1 misses), uv [M, 2]."""
    M = D.shape[0]
    normal = np.zeros((M, 3))
    surface = np.full(M, -1, np.int64)
    uv = np.zeros((M, 2))
    for kid, batch in enumerate(scene.batches(), start=1):
        sel = np.nonzero(kind == kid)[0]
        if sel.size == 0:
            continue
        n, s, c = batch.surface_info(origin, D[sel].astype(np.float64), t[sel], index[sel])
        normal[sel], surface[sel], uv[sel] = n, s, c
    return normal, surface, uv


def sky_colour(D: np.ndarray) -> np.ndarray:
    """[M, 3] float32 sky radiance from ray directions [M, 3] (world, z up)."""
    d = D / np.linalg.norm(D, axis=1, keepdims=True)
    e = np.clip(d[:, 2], 0.0, 1.0)[:, None]
    horizon = np.array([0.86, 0.9, 0.95], np.float32)
    zenith = np.array([0.35, 0.55, 0.85], np.float32)
    return (horizon + (zenith - horizon) * np.sqrt(e)).astype(np.float32)


def shade(scene: Scene, normal: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """Two-sided lambertian shading with the scene's fixed lights: [M, 3] float32 radiance."""
    lam = np.abs(normal @ scene.lights.T)
    k = 0.45 + 0.35 * lam[:, 0] + 0.2 * lam[:, 1]
    return albedo * k[:, None].astype(np.float32)


def _radiance(
    scene: Scene, origin: np.ndarray, D: np.ndarray, focal: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour [M, 3] float32, ray parameter t [M] (inf = miss) and surface id [M] of rays."""
    t, kind, index = cast(scene, origin, D)
    normal, surface, uv = hit_info(scene, origin, D, t, kind, index)
    hit = kind > 0
    colour = np.empty((D.shape[0], 3), np.float32)
    if hit.any():
        d = D[hit].astype(np.float64)
        dn = np.linalg.norm(d, axis=1)
        cos_inc = np.abs((normal[hit] * d).sum(1)) / dn
        footprint = t[hit] / (focal * dn) / np.sqrt(np.maximum(cos_inc, 0.05))
        albedo = sample_surfaces(scene.maps, surface[hit], uv[hit], footprint)
        colour[hit] = shade(scene, normal[hit], albedo)
    if (~hit).any():
        colour[~hit] = sky_colour(D[~hit]) if scene.sky else 0.0
    return colour, t, surface


def edge_pixels(surface: np.ndarray) -> np.ndarray:
    """[H, W] bool: pixels whose surface id differs from a 4-neighbour's (geometric edges)."""
    e = np.zeros(surface.shape, bool)
    dx = surface[:, 1:] != surface[:, :-1]
    dy = surface[1:, :] != surface[:-1, :]
    e[:, 1:] |= dx
    e[:, :-1] |= dx
    e[1:, :] |= dy
    e[:-1, :] |= dy
    return e


def render_view(
    scene: Scene,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    antialias: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Render one view.

    Textures are mip-mapped by the pixel footprint; with ``antialias`` the pixels on geometric
    edges (surface changes) average four more rotated-grid sub-pixel samples.

    Args:
        scene: the scene.
        cam_from_world: [3, 4] world-to-camera transform (OpenCV axes).
        K: [3, 3] intrinsics in pixels of (width, height).
        width, height: image size.
        antialias: supersample edge pixels.

    Returns:
        rgb uint8 [H, W, 3] and depth float32 [H, W] (z-depth in metres at pixel centres, 0
        where the ray hits nothing).
    """
    focal = float(np.sqrt(K[0, 0] * K[1, 1]))
    origin, D = camera_rays(cam_from_world, K, width, height, (0.0, 0.0))
    colour, t, surface = _radiance(scene, origin, D, focal)
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(height, width)
    if antialias:
        edges = np.nonzero(edge_pixels(surface.reshape(height, width)).ravel())[0]
        if edges.size:
            acc = colour[edges].copy()
            for off in AA_OFFSETS[1:]:
                _, D_off = camera_rays(cam_from_world, K, width, height, (off[0], off[1]))
                acc += _radiance(scene, origin, D_off[edges], focal)[0]
            colour[edges] = acc / len(AA_OFFSETS)
    rgb = np.clip(np.rint(colour * 255.0), 0, 255).astype(np.uint8)
    return rgb.reshape(height, width, 3), depth
