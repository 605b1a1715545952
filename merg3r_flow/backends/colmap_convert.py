"""Pure conversions from a pycolmap reconstruction to the backend contract (``SubsetPrediction``).

Frames and conventions:

- COLMAP's ``image.cam_from_world()`` is already world-to-camera with OpenCV axes; only the
  pixel centre differs (COLMAP puts the top-left pixel centre at (0.5, 0.5), OpenCV at (0, 0)).
- Three pixel grids appear: *original* (the image file after EXIF orientation), *sfm* (the
  copy given to COLMAP, downscaled to ``sfm_max_side``) and *prediction* (the sparse depth maps,
  max side ``depth_max_side``). ``a_from_b`` [2, 3] affines map OpenCV pixel coordinates of
  grid b to grid a (see :func:`merg3r_flow.backends.base.resize_crop_affine`).
- Depth is z-depth in the reconstruction's (arbitrary) units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from merg3r_flow.backends.base import affine3, resize_crop_affine
from merg3r_flow.geometry.cameras import K_from_colmap_params, distort_simple_radial

if TYPE_CHECKING:
    import pycolmap

#: COLMAP camera models the backend estimates, and where their focal/centre/extra params sit.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL")


def scaled_sizes(sizes: np.ndarray, max_side: int) -> np.ndarray:
    """[T, 2] int (width, height) of each image downscaled (never upscaled) to ``max_side``."""
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    s = np.minimum(1.0, max_side / np.maximum(sizes.max(axis=1), 1))
    return np.maximum(1, np.round(sizes * s[:, None])).astype(np.int64)


def prediction_layout(sizes: np.ndarray, max_side: int) -> tuple[int, int, np.ndarray]:
    """The common prediction grid of a subset and each image's map onto it.

    Each image is scaled (never enlarged) so that its longer side is at most ``max_side``,
    rounded to whole pixels, and placed at the top-left of a canvas as large as the largest
    scaled image (padding on the right/bottom when sizes differ).

    Args:
        sizes: [T, 2] int original (width, height).
        max_side: longest side of the prediction grid.

    Returns:
        ``(h, w, pred_from_orig)`` with ``pred_from_orig`` [T, 2, 3] float64.
    """
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    scaled = scaled_sizes(sizes, max_side)
    if len(sizes) == 0:
        return 1, 1, np.zeros((0, 2, 3))
    w, h = (int(v) for v in scaled.max(axis=0))
    A = np.stack(
        [
            resize_crop_affine(sw / ow, sh / oh)
            for (ow, oh), (sw, sh) in zip(sizes.tolist(), scaled.tolist(), strict=True)
        ]
    )
    return h, w, A


def colmap_camera_intrinsics(model: str, params: np.ndarray) -> tuple[np.ndarray, float]:
    """Pinhole part ``K`` [3, 3] (OpenCV pixel centres, the camera's own pixels) and radial
    distortion ``k1`` (0 for pinhole models) of a COLMAP camera of :data:`PINHOLE_MODELS`
    (converted by :func:`merg3r_flow.geometry.cameras.K_from_colmap_params`)."""
    if model not in PINHOLE_MODELS:
        raise ValueError(f"unsupported COLMAP camera model {model}; expected {PINHOLE_MODELS}")
    K, distortion = K_from_colmap_params(model, params)
    return K, float(distortion[0])


def transfer_intrinsics(K_src: np.ndarray, dst_from_src: np.ndarray) -> np.ndarray:
    """[..., 3, 3] intrinsics after the pixel affine ``dst_from_src`` [..., 2, 3]:
    ``A3 @ K_src`` (exact for a resize and crop, both in OpenCV pixel centres)."""
    return affine3(dst_from_src) @ np.asarray(K_src, np.float64)


def compose_affine(a_from_b: np.ndarray, b_from_c: np.ndarray) -> np.ndarray:
    """[..., 2, 3] ``a_from_c`` of two pixel affines."""
    return (affine3(a_from_b) @ affine3(b_from_c))[..., :2, :]


def invert_affine(a_from_b: np.ndarray) -> np.ndarray:
    """[..., 2, 3] ``b_from_a``."""
    return np.linalg.inv(affine3(a_from_b))[..., :2, :]


def radial_corner_displacement(k1: np.ndarray, K: np.ndarray, h: int, w: int) -> np.ndarray:
    """[T] pixels by which radial distortion ``k1`` [T] moves the farthest image corner of an
    ``h`` x ``w`` image with pinhole ``K`` [T, 3, 3]: ``f |k1| r^3`` with ``r`` the corner's
    normalised radius (``x_d = x (1 + k1 r^2)``, COLMAP's SIMPLE_RADIAL)."""
    K = np.asarray(K, np.float64).reshape(-1, 3, 3)
    f = K[:, 0, 0]
    dx = np.maximum(np.abs(-0.5 - K[:, 0, 2]), np.abs(w - 0.5 - K[:, 0, 2]))
    dy = np.maximum(np.abs(-0.5 - K[:, 1, 2]), np.abs(h - 0.5 - K[:, 1, 2]))
    r = np.hypot(dx, dy) / f
    return f * np.abs(np.asarray(k1, np.float64)) * r**3


def point_confidence(
    track_length: np.ndarray, reprojection_error: np.ndarray, sigma_px: float
) -> np.ndarray:
    """Confidence in (0, 1) of triangulated points: more views and smaller residuals are better.

    ``(1 - exp(-(L - 1) / 2)) * exp(-e^2 / (2 sigma^2))`` with ``L`` the track length (>= 2) and
    ``e`` the mean reprojection error in pixels of the SfM images.

    Args:
        track_length: [P] number of images observing each point.
        reprojection_error: [P] mean reprojection error (px).
        sigma_px: error scale (px) at which confidence falls to exp(-1/2) of its maximum.
    """
    length = np.asarray(track_length, np.float64)
    err = np.asarray(reprojection_error, np.float64)
    views = 1.0 - np.exp(-np.maximum(length - 1.0, 0.0) / 2.0)
    return views * np.exp(-(err**2) / (2.0 * sigma_px**2))


def splat_sparse_depth(
    uv: np.ndarray, z: np.ndarray, conf: np.ndarray, h: int, w: int
) -> tuple[np.ndarray, np.ndarray]:
    """Write sparse z-depths into the nearest pixel of an ``h`` x ``w`` grid (z-buffered).

    Args:
        uv: [P, 2] pixel coordinates (OpenCV centres: pixel (c, r) covers [c - .5, c + .5)).
        z: [P] z-depths; points with ``z <= 0`` or outside the grid are dropped.
        conf: [P] confidences (> 0) of the points.
        h, w: grid size.

    Returns:
        ``(depth, confidence)`` [h, w] float32; where several points land in one pixel the
        nearest wins (with its confidence); 0 where no point landed.
    """
    depth = np.zeros((h, w), np.float32)
    confidence = np.zeros((h, w), np.float32)
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1)
    conf = np.asarray(conf, np.float64).reshape(-1)
    col = np.floor(uv[:, 0] + 0.5)
    row = np.floor(uv[:, 1] + 0.5)
    keep = (
        np.isfinite(col)
        & np.isfinite(row)
        & np.isfinite(z)
        & (z > 0)
        & (conf > 0)
        & (col >= 0)
        & (col < w)
        & (row >= 0)
        & (row < h)
    )
    if not np.any(keep):
        return depth, confidence
    flat = row[keep].astype(np.int64) * w + col[keep].astype(np.int64)
    zk, ck = z[keep], conf[keep]
    order = np.lexsort((zk, flat))  # by pixel, then nearest first
    flat, zk, ck = flat[order], zk[order], ck[order]
    first = np.ones(len(flat), bool)
    first[1:] = flat[1:] != flat[:-1]
    depth.reshape(-1)[flat[first]] = zk[first]
    confidence.reshape(-1)[flat[first]] = np.maximum(ck[first], np.finfo(np.float32).tiny)
    return depth, confidence


@dataclass
class SparseModel:
    """Arrays of one reconstruction, indexed by subset position.

    Attributes:
        registered: [T] bool.
        cam_from_world: [T, 3, 4] world-to-camera (NaN where unregistered).
        K_sfm: [T, 3, 3] pinhole intrinsics in OpenCV pixels of the SfM images (NaN where
            unregistered).
        k1: [T] radial distortion of SIMPLE_RADIAL cameras (0 otherwise, NaN unregistered).
        points: [P, 3] triangulated points (world units of the reconstruction).
        point_conf: [P] confidence of each point (:func:`point_confidence`).
        obs_frame: [M] subset position of each observation; ``obs_point`` [M] its point row;
            ``obs_keypoint`` [M] its keypoint index in the image (COLMAP's point2D index).
        mean_reprojection_error: mean reprojection error of the points (px).
    """

    registered: np.ndarray
    cam_from_world: np.ndarray
    K_sfm: np.ndarray
    k1: np.ndarray
    points: np.ndarray
    point_conf: np.ndarray
    obs_frame: np.ndarray
    obs_point: np.ndarray
    obs_keypoint: np.ndarray
    mean_reprojection_error: float


def read_sparse_model(
    rec: pycolmap.Reconstruction, index_of_name: dict[str, int], t: int, sigma_px: float
) -> SparseModel:
    """Collect poses, cameras and points of ``rec``; images are matched to subset positions by
    name through ``index_of_name`` (names not in it are ignored)."""
    registered = np.zeros(t, bool)
    cam_from_world = np.full((t, 3, 4), np.nan)
    K_sfm = np.full((t, 3, 3), np.nan)
    k1 = np.full(t, np.nan)
    frame_of_image: dict[int, int] = {}
    for image_id, image in rec.images.items():
        pos = index_of_name.get(image.name)
        if pos is None or not image.has_pose:
            continue
        camera = rec.cameras[image.camera_id]
        K, dist = colmap_camera_intrinsics(camera.model.name, np.asarray(camera.params))
        registered[pos] = True
        cam_from_world[pos] = np.asarray(image.cam_from_world().matrix(), np.float64)
        K_sfm[pos] = K
        k1[pos] = dist
        frame_of_image[int(image_id)] = pos
    xyz: list[np.ndarray] = []
    lengths: list[int] = []
    errors: list[float] = []
    obs_frame: list[int] = []
    obs_point: list[int] = []
    obs_keypoint: list[int] = []
    for point in rec.points3D.values():
        seen = [
            (frame_of_image[el.image_id], int(el.point2D_idx))
            for el in point.track.elements
            if el.image_id in frame_of_image
        ]
        if not seen:
            continue
        frames = [f for f, _ in seen]
        row = len(xyz)
        xyz.append(np.asarray(point.xyz, np.float64))
        lengths.append(point.track.length())
        errors.append(float(point.error))
        obs_frame.extend(frames)
        obs_point.extend([row] * len(frames))
        obs_keypoint.extend(k for _, k in seen)
    err = np.asarray(errors, np.float64)
    return SparseModel(
        registered=registered,
        cam_from_world=cam_from_world,
        K_sfm=K_sfm,
        k1=k1,
        points=np.asarray(xyz, np.float64).reshape(-1, 3),
        point_conf=point_confidence(np.asarray(lengths), err, sigma_px),
        obs_frame=np.asarray(obs_frame, np.int64),
        obs_point=np.asarray(obs_point, np.int64),
        obs_keypoint=np.asarray(obs_keypoint, np.int64),
        mean_reprojection_error=float(err.mean()) if len(err) else float("nan"),
    )


def sparse_depth_maps(
    model: SparseModel, K_pred: np.ndarray, h: int, w: int
) -> tuple[np.ndarray, np.ndarray]:
    """[T, h, w] float32 z-depth and confidence of each registered frame from the points it
    observes, projected with the pinhole ``K_pred`` [T, 3, 3] (prediction pixels) after the
    frame's radial distortion ``model.k1`` (``x_d = x (1 + k1 |x|^2)`` in normalised
    coordinates, COLMAP's SIMPLE_RADIAL), so that each depth lands on the pixel where the image
    shows the point."""
    t = len(model.registered)
    depth = np.zeros((t, h, w), np.float32)
    conf = np.zeros((t, h, w), np.float32)
    for i in np.flatnonzero(model.registered):
        rows = model.obs_point[model.obs_frame == i]
        if len(rows) == 0:
            continue
        X = model.points[rows]
        x_cam = X @ model.cam_from_world[i, :, :3].T + model.cam_from_world[i, :, 3]
        z = x_cam[:, 2]
        k1 = float(model.k1[i]) if np.isfinite(model.k1[i]) else 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = distort_simple_radial(x_cam[:, :2] / z[:, None], k1)
            uv = xn @ K_pred[i][:2, :2].T + K_pred[i][:2, 2]
        depth[i], conf[i] = splat_sparse_depth(uv, z, model.point_conf[rows], h, w)
    return depth, conf
