"""3D position, confidence and colour of every track (MERG3R Sec. 3.4, eqs. for x_l and C_l).

``x_l = sum_k C_k X_k / sum_k C_k`` over the track's observations with depth (``X_k`` the
observation lifted with its image's world-scaled depth and aligned camera, ``C_k`` the
confidence at that pixel) and ``C_l = sum_k C_k / K_l`` (``K_l`` all observations of the track;
those without depth count with confidence 0). Tracks none of whose observations has depth are
triangulated (multi-view DLT) and take the triangulation's quality as confidence.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from merg3r_flow.tracks.triangulate import TriangulationOptions, triangulate_tracks

if TYPE_CHECKING:
    from merg3r_flow.results import AlignedImages

#: per-track method codes in :attr:`TrackPoints.method`.
FROM_DEPTH = 0
FROM_TRIANGULATION = 1
FAILED = -1


@dataclass(frozen=True)
class TrackPoints:
    """Per-track geometry.

    Attributes:
        xyz: [L, 3] float64 world points (NaN where ``valid`` is False).
        confidence: [L] float32 (mean observation confidence, or triangulation quality).
        length: [L] int64 observations per track.
        colour: [L, 3] uint8 mean RGB of the observations (zeros without colours).
        method: [L] int8 FROM_DEPTH, FROM_TRIANGULATION or FAILED.
        valid: [L] bool a position was obtained.
    """

    xyz: np.ndarray
    confidence: np.ndarray
    length: np.ndarray
    colour: np.ndarray
    method: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class ObservedCameras:
    """The camera of every observation as a row of a camera table: 8 bytes an observation,
    where per-observation [O, 3, 4] and [O, 3, 3] arrays take 168 (about 0.8 GB for the 4.5 M
    observations of a 1,000-image walk, and again for every masked copy).

    Attributes:
        row: [O] int64 row of each observation's camera; -1: none (its points are NaN).
        cam_from_world: [C, 3, 4] world-to-camera, world frame.
        K: [C, 3, 3] intrinsics at original resolution.
    """

    row: np.ndarray
    cam_from_world: np.ndarray
    K: np.ndarray

    @classmethod
    def per_observation(cls, cam_from_world: np.ndarray, K: np.ndarray) -> ObservedCameras:
        """One table row per observation ([O, 3, 4] and [O, 3, 3] given per observation)."""
        P = np.asarray(cam_from_world, np.float64)
        return cls(np.arange(len(P), dtype=np.int64), P, np.asarray(K, np.float64))

    def __len__(self) -> int:
        return int(self.row.size)

    def take(self, sel: np.ndarray | slice) -> ObservedCameras:
        """The cameras of the observations ``sel`` (the tables are shared, not copied)."""
        return ObservedCameras(self.row[sel], self.cam_from_world, self.K)

    def gather(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-observation ``(cam_from_world [O, 3, 4], K [O, 3, 3])``, NaN without a camera."""
        ok = self.row >= 0
        P = np.full((len(self), 3, 4), np.nan)
        K = np.full((len(self), 3, 3), np.nan)
        P[ok], K[ok] = self.cam_from_world[self.row[ok]], self.K[self.row[ok]]
        return P, K


#: observations lifted at once by :func:`lift_with` (its per-observation copies: ~300 B each)
LIFT_CHUNK = 1 << 20


def lift_with(xy: np.ndarray, z: np.ndarray, cameras: ObservedCameras) -> np.ndarray:
    """:func:`lift_observations` with :class:`ObservedCameras` ([O, 3] world points; NaN
    without depth or camera): each intrinsic matrix inverted once, ``LIFT_CHUNK``
    observations gathered at a time."""
    z = np.asarray(z, np.float64)
    xy = np.asarray(xy, np.float64)
    out = np.full((len(cameras), 3), np.nan)
    idx = np.flatnonzero((cameras.row >= 0) & (z > 0))
    if not idx.size:
        return out
    K_inv = np.linalg.inv(cameras.K)
    R, t = cameras.cam_from_world[:, :, :3], cameras.cam_from_world[:, :, 3]
    for lo in range(0, idx.size, LIFT_CHUNK):
        o = idx[lo : lo + LIFT_CHUNK]
        r = cameras.row[o]
        h = np.concatenate([xy[o], np.ones((o.size, 1))], axis=1)
        x_cam = np.einsum("oij,oj->oi", K_inv[r], h) * z[o][:, None]
        out[o] = np.einsum("oji,oj->oi", R[r], x_cam - t[r])
    return out


def lift_observations(
    xy: np.ndarray, z: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """[O, 3] world points of observations with per-observation cameras.

    Args:
        xy: [O, 2] pixels (original resolution, OpenCV centres).
        z: [O] world-unit z-depth (0 = none: the row is NaN).
        cam_from_world: [O, 3, 4] world-to-camera of each observation's image.
        K: [O, 3, 3] intrinsics at original resolution.
    """
    xy = np.asarray(xy, np.float64)
    z = np.asarray(z, np.float64)
    h = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    ray = np.einsum("oij,oj->oi", np.linalg.inv(np.asarray(K, np.float64)), h)
    x_cam = ray * z[:, None]
    R = np.asarray(cam_from_world, np.float64)[:, :, :3]
    t = np.asarray(cam_from_world, np.float64)[:, :, 3]
    out = np.einsum("oji,oj->oi", R, x_cam - t)
    out[~(z > 0)] = np.nan
    return out


def lift_aligned(
    image: np.ndarray, xy: np.ndarray, z: np.ndarray, conf: np.ndarray, images: AlignedImages
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each observation's aligned camera and world point.

    Args:
        image: [O] image id per observation; ``xy`` [O, 2] pixels, ``z`` [O] world z-depth
            (0: none), ``conf`` [O] its confidence.
        images: the aligned cameras (ascending ids).

    Returns:
        ``(rows_of, reg, has, X)``: [O] row of the observation's camera in ``images`` (only
        meaningful where ``reg``), [O] bool its image has an aligned camera, [O] bool it also
        has depth with a positive confidence, [O, 3] its lifted world point (NaN unless
        ``has``).
    """
    n_cams = len(images.image_ids)
    image = np.asarray(image, np.int64)
    rows_of = np.clip(np.searchsorted(images.image_ids, image), 0, max(n_cams - 1, 0))
    reg = (images.image_ids[rows_of] == image) if n_cams else np.zeros(image.size, bool)
    has = reg & (np.asarray(z) > 0) & (np.asarray(conf, np.float64) > 0)
    cameras = ObservedCameras(
        np.where(has, rows_of, -1), np.asarray(images.cam_from_world, np.float64).reshape(-1, 3, 4),
        np.asarray(images.K, np.float64).reshape(-1, 3, 3),
    )  # fmt: skip
    X = lift_with(xy, np.where(has, z, 0.0), cameras)
    return rows_of, reg, has, X


def sample_colours(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """[M, 3] uint8 RGB of ``image`` [H, W, 3] at the nearest pixels of ``xy`` [M, 2]."""
    h, w = image.shape[:2]
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    u = np.clip(np.rint(xy[:, 0]), 0, w - 1).astype(np.int64)
    v = np.clip(np.rint(xy[:, 1]), 0, h - 1).astype(np.int64)
    return image[v, u]


def locate_tracks(
    track: np.ndarray,
    num_tracks: int,
    xy: np.ndarray,
    cameras: ObservedCameras,
    z: np.ndarray,
    confidence: np.ndarray,
    colour: np.ndarray | None = None,
    triangulation: TriangulationOptions | None = None,
) -> TrackPoints:
    """Positions, confidences and colours of all tracks (see the module docstring).

    Args:
        track: [O] int track id per observation (0..L-1), e.g. ``TrackGraph.track``.
        num_tracks: L.
        xy: [O, 2] observed keypoints (original pixels, OpenCV centres).
        cameras: the aligned camera of each observation's image (world-to-camera and
            intrinsics at original resolution).
        z: [O] world-unit z-depth at the observation (``depth * s``; 0 = none).
        confidence: [O] depth confidence at the observation (>= 0; 0 = none).
        colour: optional [O, 3] uint8 RGB at the observation (see :func:`sample_colours`).
        triangulation: DLT options for tracks without depth.

    Returns:
        the per-track geometry.
    """
    track = np.asarray(track, np.int64)
    L = int(num_tracks)
    z = np.asarray(z, np.float64)
    c = np.where(z > 0, np.maximum(np.asarray(confidence, np.float64), 0.0), 0.0)
    length = np.bincount(track, minlength=L).astype(np.int64)
    X = lift_with(xy, z, cameras)
    has = c > 0
    wsum = np.bincount(track, weights=c, minlength=L)
    xyz = np.full((L, 3), np.nan)
    ok = wsum > 0
    for d in range(3):
        num = np.bincount(track[has], weights=c[has] * X[has, d], minlength=L)
        xyz[ok, d] = num[ok] / wsum[ok]
    conf = np.where(length > 0, wsum / np.maximum(length, 1), 0.0)
    method = np.where(ok, FROM_DEPTH, FAILED).astype(np.int8)

    need = ~ok & (length >= 2)
    if need.any():
        obs = need[track]
        remap = np.cumsum(need) - 1
        P, K = cameras.take(obs).gather()
        tri = triangulate_tracks(
            remap[track[obs]], np.asarray(xy)[obs], P, K, int(need.sum()), triangulation
        )
        ids = np.nonzero(need)[0]
        good = ids[tri.valid]
        xyz[good] = tri.xyz[tri.valid]
        conf[good] = tri.confidence[tri.valid]
        method[good] = FROM_TRIANGULATION
    valid = method != FAILED
    xyz[~valid] = np.nan
    conf[~valid] = 0.0
    if colour is None:
        rgb = np.zeros((L, 3), np.uint8)
    else:
        col = np.asarray(colour, np.float64)
        sums = np.stack([np.bincount(track, weights=col[:, d], minlength=L) for d in range(3)], 1)
        rgb = np.clip(np.rint(sums / np.maximum(length, 1)[:, None]), 0, 255).astype(np.uint8)
    return TrackPoints(xyz, conf.astype(np.float32), length, rgb, method, valid)


__all__ = [
    "FAILED",
    "FROM_DEPTH",
    "FROM_TRIANGULATION",
    "ObservedCameras",
    "TrackPoints",
    "lift_observations",
    "lift_with",
    "locate_tracks",
    "sample_colours",
]
