"""CPU ray-cast rendering of a ``Scene`` into an RGB image and an exact z-depth map.

Rays are generated per pixel with the OpenCV pixel-centre convention (the top-left pixel centre is
(0, 0)); the direction of pixel (u, v) in the camera frame is ``K^-1 [u, v, 1]`` (camera z = 1),
so the ray parameter of a hit is its z-depth. Colour is the mean of a centre sample and four
rotated-grid sub-pixel samples (anti-aliasing); depth comes from the centre sample only, so it
is exact at pixel centres.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.synth.primitives import T_MIN, matmul_rows
from merg3r_flow.synth.scene import Scene
from merg3r_flow.synth.textures import sample_surfaces

#: sub-pixel sample offsets (pixels): the centre first, then a rotated grid.
AA_OFFSETS = np.array(
    [[0.0, 0.0], [-0.125, -0.375], [0.375, -0.125], [0.125, 0.375], [-0.375, 0.125]]
)
#: rays cast per batch (bounds temporary memory to ~100 MB).
CHUNK = 32768
#: camera depth (m) the culling hulls are clipped at; below T_MIN, the nearest accepted hit.
Z_CLIP = 0.5 * T_MIN
#: widening (pixels) of the culling rectangles, far above the round-off of ray pixels.
CULL_PAD_PX = 1.0


def _pixel_directions(
    cam_from_world: np.ndarray, K: np.ndarray, uu: np.ndarray, vv: np.ndarray
) -> np.ndarray:
    """World directions [M, 3] float32 (camera-frame z = 1) of pixel positions (uu, vv) [M]."""
    R = cam_from_world[:, :3]
    x = (uu - K[0, 2] - K[0, 1] * (vv - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (vv - K[1, 2]) / K[1, 1]
    d_cam = np.stack([x, y, np.ones(x.size)], axis=1)
    return matmul_rows(d_cam, R).astype(np.float32)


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
    return origin, _pixel_directions(cam_from_world, K, uu.ravel(), vv.ravel())


def screen_bounds(corners: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel rectangles that contain the image of every hull in front of the camera.

    The hull of each shape's ``corners`` [S, C, 3] (world) is clipped to camera depth
    ``z >= Z_CLIP`` (its clipped vertices lie among the corners in front and the crossings of
    every corner pair with the plane), projected, and bounded. A ray with camera-frame z = 1 can
    only hit the shape (at depth t > T_MIN > Z_CLIP) if its pixel lies in the rectangle.

    Returns:
        [S, 4] float64 (u_lo, u_hi, v_lo, v_hi), widened by ``CULL_PAD_PX``; empty (lo > hi)
        for a shape entirely behind the camera.
    """
    R, tr = cam_from_world[:, :3], cam_from_world[:, 3]
    pc = np.einsum("ij,scj->sci", R, corners) + tr
    z = pc[..., 2]
    front = z >= Z_CLIP
    cross = front[:, :, None] & ~front[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(cross, (Z_CLIP - z[:, :, None]) / (z[:, None, :] - z[:, :, None]), 0.0)
    q = pc[:, :, None, :] + s[..., None] * (pc[:, None, :, :] - pc[:, :, None, :])
    S, C = z.shape
    x = np.concatenate([pc[..., 0], q[..., 0].reshape(S, C * C)], axis=1)
    y = np.concatenate([pc[..., 1], q[..., 1].reshape(S, C * C)], axis=1)
    zz = np.concatenate([np.maximum(z, Z_CLIP), np.full((S, C * C), Z_CLIP)], axis=1)
    ok = np.concatenate([front, cross.reshape(S, C * C)], axis=1)
    u = (K[0, 0] * x + K[0, 1] * y) / zz + K[0, 2]
    v = K[1, 1] * y / zz + K[1, 2]
    return np.stack(
        [
            np.where(ok, u, np.inf).min(1) - CULL_PAD_PX,
            np.where(ok, u, -np.inf).max(1) + CULL_PAD_PX,
            np.where(ok, v, np.inf).min(1) - CULL_PAD_PX,
            np.where(ok, v, -np.inf).max(1) + CULL_PAD_PX,
        ],
        axis=1,
    )


def ray_pixels(
    cam_from_world: np.ndarray, K: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions (u [M], v [M]) of world ray directions D [M, 3] (camera-frame z = 1)."""
    d = matmul_rows(D.astype(np.float64), cam_from_world[:, :3].T)
    u = (K[0, 0] * d[:, 0] + K[0, 1] * d[:, 1]) / d[:, 2] + K[0, 2]
    v = K[1, 1] * d[:, 1] / d[:, 2] + K[1, 2]
    return u, v


def _cast_all(
    scene: Scene,
    origin: np.ndarray,
    D: np.ndarray,
    t: np.ndarray,
    kind: np.ndarray,
    index: np.ndarray,
) -> None:
    M = D.shape[0]
    for kid, batch in enumerate(scene.batches(), start=1):
        if len(batch) == 0:
            continue
        for s in range(0, M, CHUNK):
            tb, kb = batch.intersect(origin, D[s : s + CHUNK])
            better = tb < t[s : s + CHUNK]
            t[s : s + CHUNK][better] = tb[better]
            kind[s : s + CHUNK][better] = kid
            index[s : s + CHUNK][better] = kb[better]


def _cast_culled(
    scene: Scene,
    origin: np.ndarray,
    D: np.ndarray,
    t: np.ndarray,
    kind: np.ndarray,
    index: np.ndarray,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    pixels: tuple[np.ndarray, np.ndarray],
) -> None:
    """``_cast_all`` restricted, shape by shape, to the rays inside its screen rectangle.

    Shapes are visited in batch order and hits replace earlier ones only when strictly nearer,
    so ties resolve exactly as in the unculled cast (lowest kind, then lowest index).
    """
    pu, pv = pixels
    order = None
    if pv.size > 1 and not bool((pv[1:] >= pv[:-1]).all()):
        order = np.argsort(pv, kind="stable")
        D, pu, pv = D[order], pu[order], pv[order]
        ts, kinds, indexs = t[order], kind[order], index[order]
    else:
        ts, kinds, indexs = t, kind, index
    for kid, batch in enumerate(scene.batches(), start=1):
        if len(batch) == 0:
            continue
        bounds = screen_bounds(batch.corners, cam_from_world, K)
        lo = np.searchsorted(pv, bounds[:, 2], side="left")
        hi = np.searchsorted(pv, bounds[:, 3], side="right")
        for k in np.nonzero((hi > lo) & (bounds[:, 1] >= bounds[:, 0]))[0]:
            i0, i1 = int(lo[k]), int(hi[k])
            row = pu[i0:i1]
            inside = (row >= bounds[k, 0]) & (row <= bounds[k, 1])
            if inside.all():
                sel = np.arange(i0, i1)
                Dk = D[i0:i1]
            else:
                sel = np.flatnonzero(inside) + i0
                if sel.size == 0:
                    continue
                Dk = D[sel]
            tb, _ = batch.singles[k].intersect(origin, Dk)
            better = tb < ts[sel]
            hit = sel[better]
            ts[hit] = tb[better]
            kinds[hit] = kid
            indexs[hit] = k
    if order is not None:
        t[order], kind[order], index[order] = ts, kinds, indexs


def cast(
    scene: Scene,
    origin: np.ndarray,
    D: np.ndarray,
    camera: tuple[np.ndarray, np.ndarray] | None = None,
    pixels: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, ...]:
    """Nearest hits of rays ``origin + t * D``.

    With ``camera`` = (cam_from_world [3, 4], K [3, 3]) of a camera centred at ``origin`` whose
    rays D have camera-frame z = 1, each shape is only tested against the rays whose pixel
    (``pixels`` = (u [M], v [M]), computed from D when None) falls inside its screen
    rectangle; the result is the same as testing every ray against every shape.

    Returns:
        t [M] float32 (inf for a miss), kind [M] int8 (0 miss, 1 rect, 2 box, 3 sphere,
        4 cylinder), index [M] int64 within that batch.
    """
    M = D.shape[0]
    t = np.full(M, np.inf, np.float32)
    kind = np.zeros(M, np.int8)
    index = np.zeros(M, np.int64)
    if camera is None:
        _cast_all(scene, origin, D, t, kind, index)
    else:
        cam_from_world, K = camera
        if pixels is None:
            pixels = ray_pixels(cam_from_world, K, D)
        _cast_culled(scene, origin, D, t, kind, index, cam_from_world, K, pixels)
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
    lam = np.abs(matmul_rows(normal, scene.lights.T))
    k = 0.45 + 0.35 * lam[:, 0] + 0.2 * lam[:, 1]
    return albedo * k[:, None].astype(np.float32)


def _radiance(
    scene: Scene,
    origin: np.ndarray,
    D: np.ndarray,
    focal: float,
    camera: tuple[np.ndarray, np.ndarray] | None = None,
    pixels: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Colour [M, 3] float32, ray parameter t [M] (inf = miss) and surface id [M] of rays."""
    t, kind, index = cast(scene, origin, D, camera, pixels)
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
    camera = (cam_from_world, K)
    origin, D = camera_rays(cam_from_world, K, width, height, (0.0, 0.0))
    uu = np.tile(np.arange(width, dtype=np.float64), height)
    vv = np.repeat(np.arange(height, dtype=np.float64), width)
    colour, t, surface = _radiance(scene, origin, D, focal, camera, (uu, vv))
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(height, width)
    if antialias:
        edges = np.nonzero(edge_pixels(surface.reshape(height, width)).ravel())[0]
        if edges.size:
            # the four extra samples of every edge pixel, cast together
            n_off = len(AA_OFFSETS) - 1
            su = np.concatenate([uu[edges] + off[0] for off in AA_OFFSETS[1:]])
            sv = np.concatenate([vv[edges] + off[1] for off in AA_OFFSETS[1:]])
            D_sub = _pixel_directions(cam_from_world, K, su, sv)
            sub = _radiance(scene, origin, D_sub, focal, camera, (su, sv))[0]
            acc = colour[edges].copy()
            for j in range(n_off):
                acc += sub[j * edges.size : (j + 1) * edges.size]
            colour[edges] = acc / len(AA_OFFSETS)
    rgb = np.clip(np.rint(colour * 255.0), 0, 255).astype(np.uint8)
    return rgb.reshape(height, width, 3), depth
