"""Analytic ray casting against batches of primitives: rectangles, boxes, spheres, cylinders.

World frame: metres, z up. A ray is ``x(t) = origin + t * d`` with one shared origin (the camera
centre) and per-ray directions ``d`` [M, 3] (not necessarily unit; when ``d`` has camera-frame
z = 1 the ray parameter ``t`` is the z-depth). Every primitive is a batch of K shapes; a hit
reports the shape index and a face index; ``surface_info`` gives world normals (unit, pointing
out of the solid / to the front of a rectangle), surface ids (texture slots) and surface
coordinates in metres for texturing. ``sample`` draws uniform surface points for the reference
point cloud.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from functools import cached_property
from typing import Self

import numpy as np

#: minimal ray parameter accepted as a hit (metres along a z = 1 ray).
T_MIN = 1e-4
#: outward inflation (m) of the culling hulls (``corners``): covers float32 round-off of hits.
CULL_MARGIN = 1e-3
#: the 8 sign patterns of a box's corners.
_SIGNS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))


#: rows per matrix product in ``matmul_rows``.
MATMUL_ROWS = 32768


def matmul_rows(x: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``x @ A`` for tall x [M, k] and small A [k, n], in row blocks of ``MATMUL_ROWS``.

    The blocks keep BLAS on its single-threaded small-matrix path: the same values per row,
    without the thread start-up that costs far more than the product on a busy 2-core machine.
    """
    A = np.ascontiguousarray(A)
    if x.shape[0] <= MATMUL_ROWS:
        return x @ A
    out = np.empty((x.shape[0], A.shape[1]), np.result_type(x, A))
    for s in range(0, x.shape[0], MATMUL_ROWS):
        np.matmul(x[s : s + MATMUL_ROWS], A, out=out[s : s + MATMUL_ROWS])
    return out


class _Batch:
    """What every primitive batch shares: single-shape views for culled ray casting."""

    def __len__(self) -> int:
        return int(self.center.shape[0])  # type: ignore[attr-defined]

    @cached_property
    def singles(self) -> tuple[Self, ...]:
        """One batch per shape (the same arrays sliced ``[k : k + 1]``), built once."""
        fields = [f.name for f in dataclasses.fields(self)]  # type: ignore[arg-type]
        return tuple(
            type(self)(**{f: getattr(self, f)[k : k + 1] for f in fields}) for k in range(len(self))
        )


def _box_corners(center: np.ndarray, Q: np.ndarray, half: np.ndarray) -> np.ndarray:
    """[K, 8, 3] world corners of oriented boxes (``Q`` [K, 3, 3], ``half`` [K, 3])."""
    local = _SIGNS[None] * half[:, None, :]
    return center[:, None, :] + np.einsum("kij,kcj->kci", Q, local)


def _local_dirs(D: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directions in each shape's local frame: three [M, K] arrays (local x, y, z components)
    from D [M, 3] and world_from_local rotations Q [K, 3, 3]."""
    K = Q.shape[0]
    W = Q.transpose(1, 2, 0).reshape(3, 3 * K).astype(D.dtype)
    P = matmul_rows(D, W)
    return P[:, :K], P[:, K : 2 * K], P[:, 2 * K :]


def _argmin_hits(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit over the K axis of ``t`` [M, K]: (t_best [M], k_best [M])."""
    if t.shape[1] == 1:
        return t[:, 0], np.zeros(t.shape[0], np.int64)
    k = np.argmin(t, axis=1)
    return np.take_along_axis(t, k[:, None], axis=1)[:, 0], k


@dataclass(frozen=True)
class Rects(_Batch):
    """K two-sided rectangles ``center + a*u + b*v``, ``|a| <= half[:,0]``, ``|b| <= half[:,1]``.

    Attributes:
        center: [K, 3] centres (m). u, v: [K, 3] orthonormal in-plane axes; the front normal is
        ``u x v``. half: [K, 2] half extents (m). surface: [K] surface ids.
    """

    center: np.ndarray
    u: np.ndarray
    v: np.ndarray
    half: np.ndarray
    surface: np.ndarray

    @cached_property
    def normal(self) -> np.ndarray:
        """[K, 3] unit front normals ``u x v``."""
        return np.cross(self.u, self.v)

    @cached_property
    def corners(self) -> np.ndarray:
        """[K, 8, 3] corners of a hull around each shape, inflated by ``CULL_MARGIN``."""
        Q = np.stack([self.u, self.v, self.normal], axis=2)
        half = np.concatenate([self.half, np.zeros((len(self), 1))], axis=1) + CULL_MARGIN
        return _box_corners(self.center, Q, half)

    def intersect(self, origin: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit per ray: ``(t [M], k [M])``; t is inf for a miss."""
        c = (self.center - origin).astype(D.dtype)
        n = self.normal.astype(D.dtype)
        A = np.concatenate([n, self.u.astype(D.dtype), self.v.astype(D.dtype)], axis=0).T
        P = matmul_rows(D, A)
        K = len(self)
        dn, du, dv = P[:, :K], P[:, K : 2 * K], P[:, 2 * K :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (c * n).sum(1) / dn
            a = t * du - (c * self.u).sum(1).astype(D.dtype)
            b = t * dv - (c * self.v).sum(1).astype(D.dtype)
        ok = (t > T_MIN) & (np.abs(a) <= self.half[:, 0]) & (np.abs(b) <= self.half[:, 1])
        return _argmin_hits(np.where(ok, t, np.inf))

    def surface_info(
        self, origin: np.ndarray, D: np.ndarray, t: np.ndarray, k: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(normals [M, 3], surface ids [M], uv [M, 2] in metres) of hits on shapes k."""
        p = origin + t[:, None] * D - self.center[k]
        uv = np.stack([(p * self.u[k]).sum(1), (p * self.v[k]).sum(1)], axis=1)
        return self.normal[k], self.surface[k], uv

    def areas(self) -> np.ndarray:
        """[K] areas in m^2."""
        return 4.0 * self.half[:, 0] * self.half[:, 1]

    def sample(
        self, rng: np.random.Generator, counts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``counts[k]`` points on shape k: (xyz, normals [P, 3]; surface [P]; uv [P, 2])."""
        k = np.repeat(np.arange(len(self)), counts)
        ab = rng.uniform(-1.0, 1.0, (k.size, 2)) * self.half[k]
        xyz = self.center[k] + ab[:, :1] * self.u[k] + ab[:, 1:] * self.v[k]
        return xyz, self.normal[k], self.surface[k], ab


@dataclass(frozen=True)
class Boxes(_Batch):
    """K solid oriented boxes.

    Attributes:
        center: [K, 3] centres (m). Q: [K, 3, 3] world_from_local rotations (columns = local
        axes). half: [K, 3] half extents (m). surface: [K, 6] surface id of face
        ``2 * axis + (1 if positive side else 0)``.
    """

    center: np.ndarray
    Q: np.ndarray
    half: np.ndarray
    surface: np.ndarray

    @cached_property
    def corners(self) -> np.ndarray:
        """[K, 8, 3] corners of each box, inflated by ``CULL_MARGIN``."""
        return _box_corners(self.center, self.Q, self.half + CULL_MARGIN)

    def intersect(self, origin: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest entering hit per ray (t [M], k [M]); rays starting inside a box miss it."""
        o = np.einsum("kij,ki->kj", self.Q, origin - self.center).astype(D.dtype)
        h = self.half.astype(D.dtype)
        tn: np.ndarray | None = None
        tf: np.ndarray | None = None
        with np.errstate(divide="ignore", invalid="ignore"):
            for axis, d in enumerate(_local_dirs(D, self.Q)):
                inv = 1.0 / np.where(d == 0, np.float32(1e-30), d)
                t1 = (-h[:, axis] - o[:, axis]) * inv
                t2 = (h[:, axis] - o[:, axis]) * inv
                lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
                tn = lo if tn is None else np.maximum(tn, lo)
                tf = hi if tf is None else np.minimum(tf, hi)
        assert tn is not None and tf is not None
        ok = (tn > T_MIN) & (tf >= tn)
        return _argmin_hits(np.where(ok, tn, np.inf))

    def _face_info(self, p_local: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, ...]:
        rel = np.abs(p_local) / self.half[k]
        axis = np.argmax(rel, axis=1)
        sign = np.sign(np.take_along_axis(p_local, axis[:, None], axis=1)[:, 0])
        sign = np.where(sign == 0, 1.0, sign)
        normal = sign[:, None] * self.Q[k, :, axis]
        face = 2 * axis + (sign > 0)
        a1 = (axis + 1) % 3
        a2 = (axis + 2) % 3
        rows = np.arange(k.size)
        uv = np.stack([p_local[rows, a1], p_local[rows, a2]], axis=1)
        return normal, self.surface[k, face], uv

    def surface_info(
        self, origin: np.ndarray, D: np.ndarray, t: np.ndarray, k: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(normals [M, 3], surface ids [M], uv [M, 2]) of hits on shapes k."""
        p = origin + t[:, None] * D - self.center[k]
        p_local = np.einsum("mij,mi->mj", self.Q[k], p)
        return self._face_info(p_local, k)

    def areas(self) -> np.ndarray:
        """[K] total surface areas in m^2."""
        hx, hy, hz = self.half[:, 0], self.half[:, 1], self.half[:, 2]
        return 8.0 * (hx * hy + hy * hz + hz * hx)

    def sample(
        self, rng: np.random.Generator, counts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Uniform points on the box surfaces: (xyz, normals, surface, uv)."""
        k = np.repeat(np.arange(len(self)), counts)
        h = self.half[k]
        face_area = np.stack([h[:, 1] * h[:, 2], h[:, 2] * h[:, 0], h[:, 0] * h[:, 1]], axis=1)
        cum = np.cumsum(face_area, axis=1)
        r = rng.uniform(0.0, 1.0, k.size) * cum[:, 2]
        axis = (r > cum[:, 0]).astype(np.int64) + (r > cum[:, 1])
        sign = np.where(rng.random(k.size) < 0.5, -1.0, 1.0)
        p_local = rng.uniform(-1.0, 1.0, (k.size, 3)) * h
        rows = np.arange(k.size)
        p_local[rows, axis] = sign * h[rows, axis]
        xyz = self.center[k] + np.einsum("mij,mj->mi", self.Q[k], p_local)
        normal, surface, uv = self._face_info(p_local, k)
        return xyz, normal, surface, uv

    def contains(self, points: np.ndarray, margin: float) -> np.ndarray:
        """[P] bool: point within ``margin`` of (or inside) any box."""
        if len(self) == 0:
            return np.zeros(points.shape[0], bool)
        rel = points[:, None, :] - self.center[None]
        local = np.einsum("kij,pki->pkj", self.Q, rel)
        return (np.abs(local) <= self.half[None] + margin).all(axis=2).any(axis=1)


@dataclass(frozen=True)
class Spheres(_Batch):
    """K solid spheres.

    Attributes:
        center: [K, 3] (m). radius: [K] (m). Q: [K, 3, 3] orientation of the texture mapping.
        surface: [K] surface ids.
    """

    center: np.ndarray
    radius: np.ndarray
    Q: np.ndarray
    surface: np.ndarray

    @cached_property
    def corners(self) -> np.ndarray:
        """[K, 8, 3] corners of each sphere's bounding cube, inflated by ``CULL_MARGIN``."""
        r = self.radius + CULL_MARGIN
        return self.center[:, None, :] + _SIGNS[None] * r[:, None, None]

    def intersect(self, origin: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest entering hit per ray (t [M], k [M])."""
        oc = (origin - self.center).astype(D.dtype)
        a = (D * D).sum(1)[:, None]
        # element-wise, not a matrix product: the same bits for any batching of the rays
        b = D[:, :1] * oc[:, 0] + D[:, 1:2] * oc[:, 1] + D[:, 2:3] * oc[:, 2]
        c = (oc * oc).sum(1) - self.radius.astype(D.dtype) ** 2
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a
        ok = (disc >= 0) & (t > T_MIN)
        return _argmin_hits(np.where(ok, t, np.inf))

    def _info_at(self, p: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, ...]:
        normal = p / self.radius[k, None]
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        local = np.einsum("mij,mi->mj", self.Q[k], normal)
        r = self.radius[k]
        lon = np.arctan2(local[:, 1], local[:, 0]) * r
        lat = np.arcsin(np.clip(local[:, 2], -1.0, 1.0)) * r
        return normal, self.surface[k], np.stack([lon, lat], axis=1)

    def surface_info(
        self, origin: np.ndarray, D: np.ndarray, t: np.ndarray, k: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(normals [M, 3], surface ids [M], uv [M, 2]) of hits on shapes k."""
        return self._info_at(origin + t[:, None] * D - self.center[k], k)

    def areas(self) -> np.ndarray:
        """[K] areas in m^2."""
        return 4.0 * np.pi * self.radius**2

    def sample(
        self, rng: np.random.Generator, counts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Uniform points on the spheres: (xyz, normals, surface, uv)."""
        k = np.repeat(np.arange(len(self)), counts)
        n = rng.standard_normal((k.size, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        p = n * self.radius[k, None]
        normal, surface, uv = self._info_at(p, k)
        return self.center[k] + p, normal, surface, uv

    def contains(self, points: np.ndarray, margin: float) -> np.ndarray:
        """[P] bool: point within ``margin`` of (or inside) any sphere."""
        if len(self) == 0:
            return np.zeros(points.shape[0], bool)
        d = np.linalg.norm(points[:, None, :] - self.center[None], axis=2)
        return (d <= self.radius[None] + margin).any(axis=1)


@dataclass(frozen=True)
class Cylinders(_Batch):
    """K solid capped cylinders along their local z axis.

    Attributes:
        center: [K, 3] (m). Q: [K, 3, 3] world_from_local rotations. radius: [K] (m).
        half_height: [K] (m). surface: [K, 3] surface ids of (side, top cap, bottom cap).
    """

    center: np.ndarray
    Q: np.ndarray
    radius: np.ndarray
    half_height: np.ndarray
    surface: np.ndarray

    @cached_property
    def corners(self) -> np.ndarray:
        """[K, 8, 3] corners of each cylinder's bounding box, inflated by ``CULL_MARGIN``."""
        half = np.stack([self.radius, self.radius, self.half_height], axis=1) + CULL_MARGIN
        return _box_corners(self.center, self.Q, half)

    def intersect(self, origin: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest entering hit per ray (t [M], k [M])."""
        o = np.einsum("kij,ki->kj", self.Q, origin - self.center).astype(D.dtype)
        dx, dy, dz = _local_dirs(D, self.Q)
        r = self.radius.astype(D.dtype)
        hz = self.half_height.astype(D.dtype)
        a = dx * dx + dy * dy
        b = o[:, 0] * dx + o[:, 1] * dy
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - r**2
        disc = b * b - a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            ts = (-b - np.sqrt(disc)) / a
            zs = o[:, 2] + ts * dz
            side_ok = (disc >= 0) & (ts > T_MIN) & (np.abs(zs) <= hz)
            cap_z = np.where(o[:, 2] >= 0, hz, -hz)
            tc = (cap_z - o[:, 2]) / dz
            xc = o[:, 0] + tc * dx
            yc = o[:, 1] + tc * dy
        cap_ok = (tc > T_MIN) & (xc * xc + yc * yc <= r**2) & (np.abs(o[:, 2]) > hz)
        t = np.minimum(np.where(side_ok, ts, np.inf), np.where(cap_ok, tc, np.inf))
        return _argmin_hits(t)

    def _info_local(self, p_local: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, ...]:
        r = self.radius[k]
        hz = self.half_height[k]
        radial = np.hypot(p_local[:, 0], p_local[:, 1])
        # the nearer boundary wins: robust to float32 round-off of hit points
        on_cap = np.abs(hz - np.abs(p_local[:, 2])) < np.abs(r - radial)
        top = p_local[:, 2] > 0
        face = np.where(on_cap, np.where(top, 1, 2), 0)
        n_local = np.zeros_like(p_local)
        safe = np.maximum(radial, 1e-12)
        n_local[:, 0] = np.where(on_cap, 0.0, p_local[:, 0] / safe)
        n_local[:, 1] = np.where(on_cap, 0.0, p_local[:, 1] / safe)
        n_local[:, 2] = np.where(on_cap, np.where(top, 1.0, -1.0), 0.0)
        normal = np.einsum("mij,mj->mi", self.Q[k], n_local)
        side_uv = np.stack([np.arctan2(p_local[:, 1], p_local[:, 0]) * r, p_local[:, 2]], axis=1)
        uv = np.where(on_cap[:, None], p_local[:, :2], side_uv)
        return normal, self.surface[k, face], uv

    def surface_info(
        self, origin: np.ndarray, D: np.ndarray, t: np.ndarray, k: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(normals [M, 3], surface ids [M], uv [M, 2]) of hits on shapes k."""
        p = origin + t[:, None] * D - self.center[k]
        return self._info_local(np.einsum("mij,mi->mj", self.Q[k], p), k)

    def areas(self) -> np.ndarray:
        """[K] areas in m^2 (side and both caps)."""
        r = self.radius
        return 2.0 * np.pi * r * (2.0 * self.half_height) + 2.0 * np.pi * r**2

    def sample(
        self, rng: np.random.Generator, counts: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Uniform points on the cylinders: (xyz, normals, surface, uv)."""
        k = np.repeat(np.arange(len(self)), counts)
        r = self.radius[k]
        hz = self.half_height[k]
        side_area = 2.0 * np.pi * r * 2.0 * hz
        cap_area = np.pi * r**2
        pick = rng.uniform(0.0, 1.0, k.size) * (side_area + 2 * cap_area)
        phi = rng.uniform(-np.pi, np.pi, k.size)
        side = pick < side_area
        rad = np.where(side, r, r * np.sqrt(rng.random(k.size)))
        p_local = np.empty((k.size, 3))
        p_local[:, 0] = rad * np.cos(phi)
        p_local[:, 1] = rad * np.sin(phi)
        top = pick < side_area + cap_area
        p_local[:, 2] = np.where(side, rng.uniform(-1.0, 1.0, k.size) * hz, np.where(top, hz, -hz))
        xyz = self.center[k] + np.einsum("mij,mj->mi", self.Q[k], p_local)
        normal, surface, uv = self._info_local(p_local, k)
        return xyz, normal, surface, uv

    def contains(self, points: np.ndarray, margin: float) -> np.ndarray:
        """[P] bool: point within ``margin`` of (or inside) any cylinder."""
        if len(self) == 0:
            return np.zeros(points.shape[0], bool)
        rel = points[:, None, :] - self.center[None]
        local = np.einsum("kij,pki->pkj", self.Q, rel)
        radial = np.hypot(local[..., 0], local[..., 1])
        inside = (radial <= self.radius[None] + margin) & (
            np.abs(local[..., 2]) <= self.half_height[None] + margin
        )
        return inside.any(axis=1)
