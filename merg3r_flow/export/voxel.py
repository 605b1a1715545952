"""A bounded voxel map that de-duplicates a streamed point cloud.

Points are binned by ``floor((x - origin) / voxel_size)``; each occupied voxel keeps the sums
of its points' positions, colours and confidences and their count, so its output point is the
exact mean of everything that fell into it. The map never holds more than ``max_points``
voxels after a merge: when a merge exceeds the budget the voxel edge doubles and neighbouring
voxels merge (cell ``i`` of edge ``v`` lies inside cell ``i >> 1`` of edge ``2 v`` on the same
grid, so merging the sums is exact), as many times as needed. New points wait in a pending
buffer of at most ``flush_points`` rows (plus one batch) between merges, so memory is bounded
by ``max_points + flush_points`` rows whatever the number of points added.

Voxel indices are packed into one int64 (21 bits per axis), so a point more than ``2**20``
voxels from ``origin`` along an axis cannot be binned; such points (far outliers) are dropped
and counted in :attr:`VoxelAccumulator.dropped`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
#: sums columns: x, y, z, r, g, b, confidence
_COLUMNS = 7


@dataclass(frozen=True)
class DenseCloud:
    """The de-duplicated cloud: one point per occupied voxel, in ascending voxel-key order.

    Attributes:
        xyz: [P, 3] float64 mean position of each voxel's points, world units.
        rgb: [P, 3] uint8 mean colour (rounded).
        confidence: [P] float32 mean confidence.
        count: [P] int64 number of input points merged into each voxel.
        voxel_size: final voxel edge, world units (after any coarsening).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    confidence: np.ndarray
    count: np.ndarray
    voxel_size: float

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def pack_keys(index: np.ndarray) -> np.ndarray:
    """[M] int64 keys of voxel indices [M, 3] int64, each in ``[-2**20, 2**20)``."""
    shifted = np.asarray(index, np.int64) + _OFFSET
    return (shifted[:, 0] << (2 * _BITS)) | (shifted[:, 1] << _BITS) | shifted[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """[M, 3] int64 voxel indices of packed ``keys`` [M] (inverse of :func:`pack_keys`)."""
    keys = np.asarray(keys, np.int64)
    out = np.empty((keys.size, 3), np.int64)
    out[:, 0] = (keys >> (2 * _BITS)) & _MASK
    out[:, 1] = (keys >> _BITS) & _MASK
    out[:, 2] = keys & _MASK
    return out - _OFFSET


def reduce_by_key(
    keys: np.ndarray, sums: np.ndarray, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum rows sharing a key: (sorted unique keys [U], sums [U, C], counts [U])."""
    if keys.size == 0:
        return keys, sums, counts
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    return (
        k[starts],
        np.add.reduceat(sums[order], starts, axis=0),
        np.add.reduceat(counts[order], starts),
    )


def auto_voxel_size(
    points: np.ndarray, max_points: int, footprint: float | None = None
) -> float | None:
    """A voxel edge for a cloud of about ``max_points`` points over the scene.

    ``D / sqrt(max_points)``, where D is the diagonal of the 1st-99th percentile box of the
    sparse ``points`` [P, 3] (a surface of area ~D^2 sampled at that spacing holds about
    ``max_points`` points), and never finer than ``footprint`` (the typical depth-sample
    spacing on the surface, world units), below which voxels would merge nothing across views.

    Returns:
        the edge in world units, or None when neither the points nor the footprint give one.
    """
    candidates = []
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) >= 2:
        lo, hi = np.percentile(pts, [1.0, 99.0], axis=0)
        diagonal = float(np.linalg.norm(hi - lo))
        if diagonal > 0:
            candidates.append(diagonal / np.sqrt(max_points))
    if footprint is not None and np.isfinite(footprint) and footprint > 0:
        candidates.append(float(footprint))
    return max(candidates) if candidates else None


class VoxelAccumulator:
    """Streams points into a voxel map of at most ``max_points`` voxels (see the module doc).

    Args:
        voxel_size: initial voxel edge, world units (> 0).
        max_points: the budget of output points (voxels).
        origin: [3] grid origin, world units (e.g. the scene centre).
        flush_points: pending rows that trigger a merge; default ``max(max_points // 4, 65536)``.
    """

    def __init__(
        self,
        voxel_size: float,
        max_points: int,
        origin: np.ndarray | None = None,
        flush_points: int | None = None,
    ) -> None:
        if not (voxel_size > 0 and np.isfinite(voxel_size)):
            raise ValueError(f"voxel_size must be a positive number, got {voxel_size}")
        if max_points < 1:
            raise ValueError(f"max_points must be >= 1, got {max_points}")
        self.voxel_size = float(voxel_size)
        self.initial_voxel_size = float(voxel_size)
        self.max_points = int(max_points)
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, np.float64).copy()
        self.flush_points = int(flush_points or max(max_points // 4, 65536))
        self.coarsenings = 0
        self.points_in = 0
        self.dropped = 0
        self._keys = np.zeros(0, np.int64)
        self._sums = np.zeros((0, _COLUMNS), np.float64)
        self._counts = np.zeros(0, np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending_rows = 0

    @property
    def stored_rows(self) -> int:
        """Rows held now (merged voxels plus pending, per-batch reduced rows)."""
        return int(self._keys.size) + self._pending_rows

    def add(self, xyz: np.ndarray, rgb: np.ndarray, confidence: np.ndarray) -> None:
        """Add points ``xyz`` [M, 3] (world units) with ``rgb`` [M, 3] (0..255) and
        ``confidence`` [M]; non-finite or out-of-grid points are dropped (counted)."""
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        m = xyz.shape[0]
        self.points_in += m
        if m == 0:
            return
        rel = (xyz - self.origin) / self.voxel_size
        finite = np.all(np.isfinite(rel), axis=1)
        index = np.floor(np.where(finite[:, None], rel, 0.0))
        ok = finite & np.all((index >= -_OFFSET) & (index < _OFFSET), axis=1)
        self.dropped += int(m - ok.sum())
        if not ok.any():
            return
        sums = np.empty((int(ok.sum()), _COLUMNS), np.float64)
        sums[:, :3] = xyz[ok]
        sums[:, 3:6] = np.asarray(rgb, np.float64).reshape(-1, 3)[ok]
        sums[:, 6] = np.asarray(confidence, np.float64).reshape(-1)[ok]
        batch = reduce_by_key(
            pack_keys(index[ok].astype(np.int64)), sums, np.ones(sums.shape[0], np.int64)
        )
        self._pending.append(batch)
        self._pending_rows += int(batch[0].size)
        if self._pending_rows >= self.flush_points:
            self._merge()

    def _merge(self) -> None:
        """Fold the pending rows into the map, then coarsen until within the budget."""
        if self._pending:
            self._keys, self._sums, self._counts = reduce_by_key(
                np.concatenate([self._keys, *(p[0] for p in self._pending)]),
                np.concatenate([self._sums, *(p[1] for p in self._pending)]),
                np.concatenate([self._counts, *(p[2] for p in self._pending)]),
            )
            self._pending.clear()
            self._pending_rows = 0
        while self._keys.size > self.max_points:
            self._coarsen()

    def _coarsen(self) -> None:
        """Double the voxel edge and merge the voxels that now share a cell (exact)."""
        index = unpack_keys(self._keys) >> 1  # floor division by 2, also for negatives
        self._keys, self._sums, self._counts = reduce_by_key(
            pack_keys(index), self._sums, self._counts
        )
        self.voxel_size *= 2.0
        self.coarsenings += 1

    def finish(self) -> DenseCloud:
        """Merge what is pending and return the cloud (at most ``max_points`` points)."""
        self._merge()
        counts = self._counts.astype(np.float64)[:, None]
        mean = self._sums / np.where(counts > 0, counts, 1.0)
        return DenseCloud(
            xyz=mean[:, :3],
            rgb=np.clip(np.rint(mean[:, 3:6]), 0, 255).astype(np.uint8),
            confidence=mean[:, 6].astype(np.float32),
            count=self._counts.copy(),
            voxel_size=self.voxel_size,
        )
