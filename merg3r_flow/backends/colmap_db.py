"""A COLMAP database built from ``embed``'s local features (no second feature extraction).

:func:`write_feature_database` adds, for each image of a subset, its camera (one shared or one
per image), a trivial rig and a frame (COLMAP 4's data model), the image, its keypoints and,
for SIFT, its descriptors, so that COLMAP's own matcher and verification can run on them. Other
features (ALIKED, DISK, SuperPoint) have no COLMAP matcher that runs offline: their pairs are
matched by our matcher and written with :func:`write_pair_matches`, then verified by
``pycolmap.verify_matches``.

Keypoint ``k`` of an image in the database is keypoint ``k`` of the image in
``embed/features.zarr``, so verified matches read back by :func:`read_verified_matches` index
the shared features directly. COLMAP's pixel convention puts the centre of the top-left pixel
at (0.5, 0.5); ours (OpenCV) at (0, 0): keypoints are written shifted by +0.5
(:func:`merg3r_flow.geometry.cameras.colmap_from_opencv_pixels`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from merg3r_flow.features.base import Features
from merg3r_flow.geometry.cameras import colmap_from_opencv_pixels


def sift_to_colmap(descriptors: np.ndarray) -> np.ndarray:
    """[K, 128] unit-norm RootSIFT float descriptors -> COLMAP's uint8 SIFT descriptors.

    COLMAP normalises its SIFT descriptors the same way (L1, square root: unit L2 norm) and
    stores ``round(512 * d)`` clipped to [0, 255].
    """
    d = np.asarray(descriptors, np.float32)
    return np.clip(np.round(d * 512.0), 0, 255).astype(np.uint8)


def add_rig(pycolmap: ModuleType, db: Any, camera_id: int) -> int:
    """Write a trivial rig holding camera ``camera_id`` (COLMAP 4's data model) into the open
    database ``db``; returns its id."""
    rig = pycolmap.Rig()
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id))
    return int(db.write_rig(rig))


def image_frame(pycolmap: ModuleType, rig_id: int, camera_id: int, image_id: int) -> Any:
    """A frame of rig ``rig_id`` holding image ``image_id`` of camera ``camera_id`` (not yet
    written)."""
    frame = pycolmap.Frame()
    frame.rig_id = rig_id
    frame.add_data_id(
        pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id), image_id)
    )
    return frame


def add_camera(pycolmap: ModuleType, db: Any, camera: Any) -> tuple[int, int]:
    """Write ``camera`` and a trivial rig holding it into the open database ``db``; returns
    (camera id, rig id)."""
    camera_id = int(db.write_camera(camera))
    return camera_id, add_rig(pycolmap, db, camera_id)


def add_image(
    pycolmap: ModuleType,
    db: Any,
    name: str,
    camera_id: int,
    rig_id: int,
    keypoints: np.ndarray,
    sift_descriptors: np.ndarray | None = None,
) -> int:
    """Write an image of camera ``camera_id`` (in rig ``rig_id``), its frame and its
    ``keypoints`` [K, 2] (OpenCV pixels; written in COLMAP's centres) and, when given, its SIFT
    descriptors [K, 128] (unit-norm floats, written in COLMAP's uint8 form); returns its id."""
    image_id = int(db.write_image(pycolmap.Image(name=name, camera_id=camera_id)))
    db.write_frame(image_frame(pycolmap, rig_id, camera_id, image_id))
    kp = np.asarray(keypoints, np.float32).reshape(-1, 2)
    db.write_keypoints(image_id, colmap_from_opencv_pixels(kp))
    if sift_descriptors is not None:
        data = sift_to_colmap(sift_descriptors)
        db.write_descriptors(
            image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, data)
        )
    return image_id


def position_name(i: int) -> str:
    """The database name of the subset's image at position ``i`` (features imported from
    ``embed``: no image file exists, the name only orders and identifies it)."""
    return f"{i:06d}.png"


@dataclass(frozen=True)
class DatabaseImages:
    """What :func:`write_feature_database` wrote.

    Attributes:
        names: T image names in the database (subset position order).
        image_ids: [T] COLMAP image ids.
        camera_ids: [T] COLMAP camera ids (all equal for a shared camera).
    """

    names: list[str]
    image_ids: np.ndarray
    camera_ids: np.ndarray


def write_feature_database(
    pycolmap: ModuleType,
    database: Path,
    features: Sequence[Features],
    camera_model: str,
    single_camera: bool,
    with_descriptors: bool,
) -> DatabaseImages:
    """Create ``database`` with one image per entry of ``features`` (subset order).

    Args:
        pycolmap: the pycolmap module.
        database: path of the new SQLite database.
        features: per image, its features at original resolution (keypoints in OpenCV pixels).
        camera_model: COLMAP model name, e.g. ``SIMPLE_RADIAL``; each camera starts at
            COLMAP's default focal length guess (1.2 x the longest side) at original size.
        single_camera: one camera for every image (they must all have the same size).
        with_descriptors: also write the descriptors (SIFT only: COLMAP's uint8 form).

    Returns:
        the names (:func:`position_name` of each position) and ids written.
    """
    db = pycolmap.Database.open(str(database))
    names, image_ids, camera_ids = [], [], []
    shared: int | None = None
    try:
        for i, feats in enumerate(features):
            w, h = (int(v) for v in feats.image_size)
            if shared is None or not single_camera:
                camera = pycolmap.Camera.create_from_model_name(
                    0, camera_model, 1.2 * max(w, h), w, h
                )
                shared, rig_id = add_camera(pycolmap, db, camera)
            camera_id = shared
            name = position_name(i)
            image_id = add_image(
                pycolmap, db, name, camera_id, rig_id, feats.keypoints,
                feats.descriptors if with_descriptors else None,
            )  # fmt: skip
            names.append(name)
            image_ids.append(image_id)
            camera_ids.append(camera_id)
    finally:
        db.close()
    return DatabaseImages(names, np.asarray(image_ids, np.int64), np.asarray(camera_ids, np.int64))


def write_pair_matches(
    pycolmap: ModuleType,
    database: Path,
    images: DatabaseImages,
    pairs: np.ndarray,
    matches: Sequence[np.ndarray],
) -> None:
    """Write putative matches (not yet verified) of subset-position ``pairs`` [P, 2].

    Args:
        matches: per pair, [M, 2] keypoint indices (first image, second image).
    """
    db = pycolmap.Database.open(str(database))
    try:
        for (i, j), m in zip(np.asarray(pairs).tolist(), matches, strict=True):
            db.write_matches(
                int(images.image_ids[i]), int(images.image_ids[j]), np.asarray(m, np.uint32)
            )
    finally:
        db.close()


def database_images(pycolmap: ModuleType, database: Path, names: Sequence[str]) -> DatabaseImages:
    """The ids of the images named ``names`` (subset position order) in a database that
    COLMAP's own extraction wrote."""
    db = pycolmap.Database.open(str(database))
    try:
        by_name = {im.name: im for im in db.read_all_images()}
    finally:
        db.close()
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(f"database_images: {missing[:3]} are not in {database}")
    rows = [by_name[n] for n in names]
    return DatabaseImages(
        list(names),
        np.asarray([int(im.image_id) for im in rows], np.int64),
        np.asarray([int(im.camera_id) for im in rows], np.int64),
    )


def read_verified_matches(
    pycolmap: ModuleType, database: Path, images: DatabaseImages, min_inliers: int
) -> dict[tuple[int, int], np.ndarray]:
    """(i, j) subset positions, i < j -> [M, 2] int32 verified inlier keypoint ids (of i, of
    j), for every pair with at least ``min_inliers`` of them."""
    position = {int(v): p for p, v in enumerate(images.image_ids.tolist())}
    db = pycolmap.Database.open(str(database))
    try:
        pair_ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    out: dict[tuple[int, int], np.ndarray] = {}
    for pair_id, geometry in zip(pair_ids, geometries, strict=True):
        a, b = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pair_id)))
        m = np.asarray(geometry.inlier_matches, np.int64).reshape(-1, 2)
        if len(m) < min_inliers or a not in position or b not in position:
            continue
        i, j = position[a], position[b]
        if i > j:
            i, j, m = j, i, m[:, ::-1]
        out[(i, j)] = np.ascontiguousarray(m, np.int32)
    return out


def split_shared_camera(pycolmap: ModuleType, database: Path) -> int:
    """Give every image its own camera (a copy of the one it shares, in a rig of its own),
    keeping features, matches and two-view geometries; returns the cameras added."""
    db = pycolmap.Database.open(str(database))
    added = 0
    try:
        seen: set[int] = set()
        frames = {int(d.id): f for f in db.read_all_frames() for d in f.image_ids}
        for image in sorted(db.read_all_images(), key=lambda im: int(im.image_id)):
            if int(image.camera_id) not in seen:
                seen.add(int(image.camera_id))
                continue
            camera = db.read_camera(image.camera_id)
            camera.camera_id = pycolmap.INVALID_CAMERA_ID
            camera_id, rig_id = add_camera(pycolmap, db, camera)
            frame = image_frame(pycolmap, rig_id, camera_id, int(image.image_id))
            frame.frame_id = frames[int(image.image_id)].frame_id
            db.update_frame(frame)
            image.camera_id = camera_id
            db.update_image(image)
            added += 1
    finally:
        db.close()
    return added


def join_cameras(pycolmap: ModuleType, database: Path) -> int:
    """Give every image the camera of the image with the lowest id (in one rig, a frame per
    image), keeping features, matches and two-view geometries: the inverse of
    :func:`split_shared_camera`. The other cameras stay in the database, used by no image
    (its API deletes no single camera), and so in no model; returns how many images moved."""
    db = pycolmap.Database.open(str(database))
    moved = 0
    try:
        images = sorted(db.read_all_images(), key=lambda im: int(im.image_id))
        if len({int(im.camera_id) for im in images}) <= 1:
            return 0
        camera_id = int(images[0].camera_id)
        db.clear_frames()
        db.clear_rigs()
        rig_id = add_rig(pycolmap, db, camera_id)
        for image in images:
            frame = image_frame(pycolmap, rig_id, camera_id, int(image.image_id))
            image.frame_id = int(db.write_frame(frame))
            moved += int(image.camera_id) != camera_id
            image.camera_id = camera_id
            db.update_image(image)
    finally:
        db.close()
    return moved


def keep_verified_pairs(pycolmap: ModuleType, database: Path, min_inliers: int) -> list[str]:
    """Forget every two-view geometry, keeping the putative matches, and return the pairs that
    had at least ``min_inliers`` inliers, as lines ``name_a name_b`` of a COLMAP match list
    (to verify those pairs again with other options)."""
    db = pycolmap.Database.open(str(database))
    try:
        name = {int(im.image_id): im.name for im in db.read_all_images()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
        kept = []
        for pair_id, count in zip(pair_ids, counts, strict=True):
            if int(count) >= min_inliers:
                a, b = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pair_id)))
                kept.append(f"{name[a]} {name[b]}\n")
        db.clear_two_view_geometries()
    finally:
        db.close()
    return kept
