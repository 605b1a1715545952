"""The dense reference point cloud: uniform surface samples kept when a scene camera sees them.

Visibility is exact: a candidate is seen by a camera when it faces the camera, projects inside
the image and the ray from the camera centre towards it first hits the scene at the candidate
itself.
"""

from __future__ import annotations

import numpy as np

from merg3r_flow.synth.primitives import matmul_rows
from merg3r_flow.synth.render import cast
from merg3r_flow.synth.scene import Scene
from merg3r_flow.synth.textures import sample_surfaces

#: most unseen candidates tested per frame (bounds the per-frame cost for long sequences).
MAX_TESTS_PER_FRAME = 60_000


def sample_candidates(
    scene: Scene, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """About ``count`` points uniform by area on all surfaces.

    Returns:
        xyz [P, 3] float64 (m), unit normals [P, 3] (out of solids / rectangle fronts), albedo
        colours [P, 3] uint8.
    """
    areas = [b.areas() if len(b) else np.zeros(0) for b in scene.batches()]
    total = sum(a.sum() for a in areas)
    xyz, nrm, col = [], [], []
    for batch, a in zip(scene.batches(), areas, strict=True):
        if len(batch) == 0:
            continue
        counts = rng.poisson(a / total * count)
        p, n, s, uv = batch.sample(rng, counts)
        xyz.append(p)
        nrm.append(n)
        col.append(sample_surfaces(scene.maps, s, uv))
    normals = np.concatenate(nrm)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    rgb = np.clip(np.rint(np.concatenate(col) * 255.0), 0, 255).astype(np.uint8)
    return np.concatenate(xyz), normals, rgb


def mark_visible(
    scene: Scene,
    xyz: np.ndarray,
    normals: np.ndarray,
    seen: np.ndarray,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
) -> None:
    """Set ``seen[i] = True`` for the unseen candidates that camera (cam_from_world [3, 4],
    K [3, 3], image width x height) sees; modifies ``seen`` [P] in place."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    centre = -R.T @ t
    todo = np.nonzero(~seen)[0]
    if todo.size == 0:
        return
    p = xyz[todo]
    a = (centre - p) * normals[todo]
    facing = (a[:, 0] + a[:, 1]) + a[:, 2] > 0
    todo, p = todo[facing], p[facing]
    pc = matmul_rows(p, R.T) + t
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 1] * pc[:, 1] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    inside = (z > 1e-3) & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    todo, pc, z, u, v = todo[inside], pc[inside], z[inside], u[inside], v[inside]
    if todo.size > MAX_TESTS_PER_FRAME:
        keep = np.linspace(0, todo.size - 1, MAX_TESTS_PER_FRAME).astype(np.int64)
        todo, pc, z, u, v = todo[keep], pc[keep], z[keep], u[keep], v[keep]
    if todo.size == 0:
        return
    D = matmul_rows(pc / z[:, None], R).astype(np.float32)
    t_hit, _, _ = cast(scene, centre, D, (cam_from_world, K), (u, v))
    seen[todo[t_hit >= z * (1.0 - 1e-4) - 1e-5]] = True
