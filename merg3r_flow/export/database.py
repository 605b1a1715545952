"""A COLMAP database of our features and verified matches (``export --database``).

What ``colmap mapper``, ``glomap mapper``, ``pycolmap.incremental_mapping`` / ``global_mapping``
or hloc's triangulation read to reconstruct again from our matches, without extracting or
matching anything (COLMAP 4's data model, written through pycolmap's ``Database`` API):

- one image per image of ``embed/features.zarr``, named by its catalogue path (the exported
  model's names, so ``--image_path`` is the input image folder or ``export/images``);
- cameras: a registered image keeps the exported model's camera (shared where the model shares
  it), marked as a focal-length prior; any other image gets its own SIMPLE_RADIAL camera at
  COLMAP's default guess (focal length 1.2 x the longest side, principal point at the centre);
  one trivial rig and one frame per camera and image;
- keypoints: every keypoint of ``embed/features.zarr`` (keypoint ``k`` there is keypoint ``k``
  here), shifted by +0.5 to COLMAP's pixel centres; SIFT descriptors in COLMAP's uint8 form
  (learned descriptors have no COLMAP reader and are left out: mapping does not need them);
- matches and two-view geometries: every pair of ``match/matches.parquet`` with its verified
  matches, which are also the geometry's inliers. A pair of two registered images is
  ``CALIBRATED``, with ``cam2_from_cam1``, ``E`` and ``F`` from the exported cameras; a pair
  with an unregistered image is ``UNCALIBRATED``, with ``F`` fitted to its matches (8-point).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.backends.colmap_db import add_camera, add_image
from merg3r_flow.geometry.cameras import colmap_from_opencv_pixels
from merg3r_flow.geometry.rotations import skew


@dataclass(frozen=True)
class DatabaseCounts:
    """What :func:`write_database` wrote."""

    images: int
    cameras: int
    keypoints: int
    pairs: int
    matches: int
    calibrated_pairs: int


def _pose(image: Any) -> np.ndarray:
    return np.asarray(image.cam_from_world().matrix(), np.float64)


def relative_geometry(
    cam1_from_world: np.ndarray, K1: np.ndarray, cam2_from_world: np.ndarray, K2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cam2_from_cam1 [3, 4], E [3, 3], F [3, 3]) of two cameras (``cam_from_world`` [3, 4],
    ``K`` [3, 3] in the pixel convention ``F`` is wanted in); ``x2^T F x1 = 0``."""
    R1, t1 = cam1_from_world[:, :3], cam1_from_world[:, 3]
    R2, t2 = cam2_from_world[:, :3], cam2_from_world[:, 3]
    R = R2 @ R1.T
    t = t2 - R @ t1
    E = skew(t) @ R
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    return np.concatenate([R, t[:, None]], axis=1), E, F


def _fundamental(xy1: np.ndarray, xy2: np.ndarray) -> np.ndarray | None:
    import cv2

    if len(xy1) < 8:
        return None
    F, _ = cv2.findFundamentalMat(xy1.astype(np.float64), xy2.astype(np.float64), cv2.FM_8POINT)
    return None if F is None or F.shape != (3, 3) else F


def pair_blocks(image_a: np.ndarray, image_b: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    """[(a, b, rows)] the rows of each image pair of a match table (any row order)."""
    if not len(image_a):
        return []
    key = np.stack([np.asarray(image_a, np.int64), np.asarray(image_b, np.int64)], axis=1)
    pairs, inverse = np.unique(key, axis=0, return_inverse=True)
    order = np.argsort(inverse.reshape(-1), kind="stable")
    bounds = np.searchsorted(inverse.reshape(-1)[order], np.arange(len(pairs) + 1))
    return [
        (int(a), int(b), order[bounds[k] : bounds[k + 1]])
        for k, (a, b) in enumerate(pairs.tolist())
    ]


def write_database(
    path: Path,
    rec: Any,
    names: Mapping[int, str],
    sizes: Mapping[int, tuple[int, int]],
    keypoints_of: Callable[[int], np.ndarray],
    descriptors_of: Callable[[int], np.ndarray] | None,
    image_ids: np.ndarray,
    matches: Mapping[str, np.ndarray],
) -> DatabaseCounts:
    """Write the database at ``path`` (a new file; the caller makes the write atomic).

    Args:
        path: the SQLite file to create.
        rec: the exported ``pycolmap.Reconstruction`` (cameras and poses of registered images).
        names: image id -> catalogue path (the model's image names).
        sizes: image id -> (width, height), original pixels.
        keypoints_of: image id -> [K, 2] keypoints (original pixels, OpenCV centres).
        descriptors_of: image id -> [K, 128] SIFT descriptors, or None (not written).
        image_ids: [N] the images to write (those with features).
        matches: ``match/matches.parquet`` columns ``image_a``, ``kp_a``, ``image_b``, ``kp_b``.
    """
    import pycolmap

    in_model = {image.name: image for image in rec.images.values()}
    db = pycolmap.Database.open(str(path))
    db_id: dict[int, int] = {}
    posed: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # image id -> (cam_from_world, K)
    cameras: dict[int, tuple[int, int]] = {}  # model camera id -> database (camera, rig) ids
    written_cameras = 0
    n_keypoints = 0

    def new_camera(camera: Any) -> tuple[int, int]:
        nonlocal written_cameras
        written_cameras += 1
        return add_camera(pycolmap, db, camera)

    try:
        for image_id in sorted(int(i) for i in image_ids):
            name = names[image_id]
            image = in_model.get(name)
            if image is not None:
                model_camera = rec.cameras[image.camera_id]
                if image.camera_id not in cameras:
                    camera = pycolmap.Camera(
                        model=model_camera.model_name, width=model_camera.width,
                        height=model_camera.height, params=list(model_camera.params),
                    )  # fmt: skip
                    camera.has_prior_focal_length = True
                    cameras[image.camera_id] = new_camera(camera)
                camera_id, rig_id = cameras[image.camera_id]
                # F in COLMAP's pixel convention, like the keypoints written
                posed[image_id] = (_pose(image), np.asarray(model_camera.calibration_matrix()))
            else:
                w, h = sizes[image_id]
                camera = pycolmap.Camera.create_from_model_name(
                    0, "SIMPLE_RADIAL", 1.2 * max(w, h), int(w), int(h)
                )
                camera_id, rig_id = new_camera(camera)
            kp = np.asarray(keypoints_of(image_id), np.float32).reshape(-1, 2)
            written = add_image(
                pycolmap, db, name, camera_id, rig_id, kp,
                descriptors_of(image_id) if descriptors_of is not None else None,
            )  # fmt: skip
            n_keypoints += len(kp)
            db_id[image_id] = written

        n_pairs = n_matches = calibrated = 0
        col = {k: np.asarray(matches[k]) for k in ("image_a", "kp_a", "image_b", "kp_b")}
        for a, b, rows in pair_blocks(col["image_a"], col["image_b"]):
            if a not in db_id or b not in db_id:
                continue
            m = np.stack([col["kp_a"][rows], col["kp_b"][rows]], axis=1).astype(np.uint32)
            db.write_matches(db_id[a], db_id[b], m)
            geometry = pycolmap.TwoViewGeometry()
            if a in posed and b in posed:
                (T1, K1), (T2, K2) = posed[a], posed[b]
                pose, E, F = relative_geometry(T1, K1, T2, K2)
                geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                geometry.cam2_from_cam1 = pycolmap.Rigid3d(
                    pycolmap.Rotation3d(pose[:, :3]), pose[:, 3]
                )
                geometry.E, geometry.F = E, F
                calibrated += 1
            else:
                xy1 = colmap_from_opencv_pixels(keypoints_of(a)[col["kp_a"][rows]])
                xy2 = colmap_from_opencv_pixels(keypoints_of(b)[col["kp_b"][rows]])
                F = _fundamental(xy1, xy2)
                if F is None:
                    continue
                geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                geometry.F = F
            geometry.inlier_matches = m
            db.write_two_view_geometry(db_id[a], db_id[b], geometry)
            n_pairs += 1
            n_matches += len(m)
    finally:
        db.close()
    return DatabaseCounts(
        images=len(db_id), cameras=written_cameras, keypoints=n_keypoints, pairs=n_pairs,
        matches=n_matches, calibrated_pairs=calibrated,
    )  # fmt: skip


__all__ = ["DatabaseCounts", "pair_blocks", "relative_geometry", "write_database"]
