"""Read the bundle-adjust artifacts (and the catalogue names) that the export writes out.

Frames and units: the BA world frame; cameras ``cam_from_world`` 3x4 (OpenCV axes), K in pixels
of each image's original resolution with OpenCV pixel centres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from merg3r_flow.artifacts import artifact_path
from merg3r_flow.errors import InputError

#: the bundle-adjust artifacts the export reads (their names in ``bundle-adjust``'s outputs)
BA_TABLES: tuple[str, ...] = ("cameras", "points", "observations")
_RERUN_BA = "rerun `merg3r bundle-adjust --force`"


@dataclass(frozen=True)
class RefinedCameras:
    """The registered cameras of ``bundle-adjust/cameras.parquet``, by ascending image id.

    Attributes:
        image_ids: [N] catalogue ids.
        cam_from_world: [N, 3, 4] world-to-camera.
        K: [N, 3, 3] original pixels, OpenCV centres.
        k1: [N] radial distortion (0 for PINHOLE).
        model: [N] BA camera model names (PINHOLE or SIMPLE_RADIAL).
        camera_id: [N] intrinsics group, -1 when the BA gave none (own group).
        width, height: [N] original image size, pixels.
        unregistered: number of catalogued images without a camera.
    """

    image_ids: np.ndarray
    cam_from_world: np.ndarray
    K: np.ndarray
    k1: np.ndarray
    model: tuple[str, ...]
    camera_id: np.ndarray
    width: np.ndarray
    height: np.ndarray
    unregistered: int

    def index(self) -> dict[int, int]:
        """image id -> row."""
        return {int(i): n for n, i in enumerate(self.image_ids)}

    def __len__(self) -> int:
        return int(self.image_ids.size)


@dataclass(frozen=True)
class RefinedPoints:
    """``bundle-adjust/points.parquet``: [P] track ids, [P, 3] xyz (world), [P, 3] uint8 rgb,
    [P] float32 confidence, [P] float32 mean reprojection error (pixels)."""

    track_id: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    confidence: np.ndarray
    mean_error: np.ndarray

    def __len__(self) -> int:
        return int(self.track_id.size)


@dataclass(frozen=True)
class KeptObservations:
    """The kept rows of ``bundle-adjust/observations.parquet``, sorted by (image, keypoint).

    Attributes:
        track_id, image_id: [O] int64.
        keypoint_id: [O] int64 keypoint id in ``embed/features.zarr``.
        xy: [O, 2] float64 original pixels, OpenCV centres.
        error_after: [O] float32 reprojection error after BA, pixels.
        total: number of rows in the table (kept or not).
    """

    track_id: np.ndarray
    image_id: np.ndarray
    keypoint_id: np.ndarray
    xy: np.ndarray
    error_after: np.ndarray
    total: int

    def __len__(self) -> int:
        return int(self.track_id.size)


@dataclass(frozen=True)
class BundleAdjusted:
    """Everything the export needs from ``bundle-adjust/``."""

    cameras: RefinedCameras
    points: RefinedPoints
    observations: KeptObservations


def require_bundle(ba_dir: Path) -> None:
    """InputError naming the first missing bundle-adjust table."""
    for name in BA_TABLES:
        path = artifact_path(ba_dir, "bundle-adjust", name)
        if not path.is_file():
            raise InputError(
                f"{path}: bundle-adjust output is missing; run `merg3r bundle-adjust` first"
            )


def read_cameras(ba_dir: Path) -> RefinedCameras:
    """The registered BA cameras; InputError when a registered row lacks its pose or K."""
    from merg3r_flow.schemas.bundle import BACameraRow
    from merg3r_flow.store import read_table

    path = artifact_path(ba_dir, "bundle-adjust", "cameras")
    rows = read_table(path, BACameraRow).to_pylist()
    reg = sorted((r for r in rows if r["registered"]), key=lambda r: r["image_id"])
    for r in reg:
        if r["cam_from_world"] is None or r["K"] is None:
            raise InputError(
                f"{path}: registered image {r['image_id']} has no pose or K; {_RERUN_BA}"
            )
    poses = np.array([r["cam_from_world"] for r in reg], np.float64).reshape(-1, 3, 4)
    K = np.array([r["K"] for r in reg], np.float64).reshape(-1, 3, 3)
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(K))):
        raise InputError(f"{path}: non-finite camera values; {_RERUN_BA}")
    return RefinedCameras(
        image_ids=np.array([r["image_id"] for r in reg], np.int64),
        cam_from_world=poses,
        K=K,
        k1=np.array([r["k1"] for r in reg], np.float64),
        model=tuple(str(r["model"]) for r in reg),
        camera_id=np.array([-1 if r["camera_id"] is None else r["camera_id"] for r in reg]),
        width=np.array([r["width"] for r in reg], np.int64),
        height=np.array([r["height"] for r in reg], np.int64),
        unregistered=len(rows) - len(reg),
    )


def read_points(ba_dir: Path) -> RefinedPoints:
    """The BA points, by ascending track id; InputError on non-finite positions."""
    from merg3r_flow.schemas.bundle import BAPointRow
    from merg3r_flow.store import column_numpy, read_table

    path = artifact_path(ba_dir, "bundle-adjust", "points")
    t = read_table(path, BAPointRow)
    col = {k: column_numpy(t.column(k)) for k in t.column_names}
    order = np.argsort(col["track_id"], kind="stable")
    xyz = np.stack([col["x"], col["y"], col["z"]], axis=1)[order].astype(np.float64)
    if not np.all(np.isfinite(xyz)):
        raise InputError(f"{path}: non-finite point positions; {_RERUN_BA}")
    track = col["track_id"][order].astype(np.int64)
    if np.any(np.diff(track) == 0):
        raise InputError(f"{path}: duplicate track ids; {_RERUN_BA}")
    return RefinedPoints(
        track_id=track,
        xyz=xyz.reshape(-1, 3),
        rgb=np.stack([col["r"], col["g"], col["b"]], axis=1)[order].astype(np.uint8),
        confidence=col["confidence"][order].astype(np.float32),
        mean_error=col["mean_error"][order].astype(np.float32),
    )


def read_observations(ba_dir: Path) -> KeptObservations:
    """The kept BA observations, sorted by (image, keypoint)."""
    from merg3r_flow.schemas.bundle import BAObservationRow
    from merg3r_flow.store import column_numpy, read_table

    t = read_table(artifact_path(ba_dir, "bundle-adjust", "observations"), BAObservationRow)
    col = {k: column_numpy(t.column(k)) for k in t.column_names}
    keep = np.asarray(col["kept"], bool)
    image = col["image_id"][keep].astype(np.int64)
    keypoint = col["keypoint_id"][keep].astype(np.int64)
    order = np.lexsort((keypoint, image))
    xy = np.stack([col["x"], col["y"]], axis=1)[keep][order].astype(np.float64)
    return KeptObservations(
        track_id=col["track_id"][keep][order].astype(np.int64),
        image_id=image[order],
        keypoint_id=keypoint[order],
        xy=xy.reshape(-1, 2),
        error_after=col["error_after"][keep][order].astype(np.float32),
        total=t.num_rows,
    )


def read_bundle(ba_dir: Path) -> BundleAdjusted:
    """Read and cross-check the three bundle-adjust tables.

    Raises:
        InputError: a table is missing, or a kept observation names an unregistered image or
            an unknown track, or two kept observations share an (image, keypoint).
    """
    ba_dir = Path(ba_dir)
    require_bundle(ba_dir)
    cameras = read_cameras(ba_dir)
    points = read_points(ba_dir)
    obs = read_observations(ba_dir)
    where = artifact_path(ba_dir, "bundle-adjust", "observations")
    bad_image = ~np.isin(obs.image_id, cameras.image_ids)
    if bad_image.any():
        raise InputError(
            f"{where}: kept observation of unregistered image {int(obs.image_id[bad_image][0])}; "
            f"{_RERUN_BA}"
        )
    bad_track = ~np.isin(obs.track_id, points.track_id)
    if bad_track.any():
        raise InputError(
            f"{where}: kept observation of unknown track {int(obs.track_id[bad_track][0])}; "
            f"{_RERUN_BA}"
        )
    same = (np.diff(obs.image_id) == 0) & (np.diff(obs.keypoint_id) == 0)
    if same.any():
        i = int(np.flatnonzero(same)[0])
        raise InputError(
            f"{where}: keypoint {int(obs.keypoint_id[i])} of image {int(obs.image_id[i])} is "
            f"kept in two tracks; {_RERUN_BA}"
        )
    return BundleAdjusted(cameras=cameras, points=points, observations=obs)


def image_names(embed_dir: Path) -> dict[int, str]:
    """image_id -> catalogue relpath (POSIX) of every catalogued image."""
    return {i: name for i, (name, _w, _h) in read_catalogue(embed_dir).items()}


def read_catalogue(embed_dir: Path) -> dict[int, tuple[str, int, int]]:
    """image_id -> (relpath, width, height) of every catalogued image (sizes after EXIF
    orientation, pixels)."""
    from merg3r_flow.schemas.artifacts import CatalogRow
    from merg3r_flow.store import read_table

    rows = read_table(artifact_path(embed_dir, "embed", "catalog"), CatalogRow).to_pylist()
    return {r["image_id"]: (r["relpath"], r["width"], r["height"]) for r in rows}


def check_sizes(cameras: RefinedCameras, catalogue: dict[int, tuple[str, int, int]]) -> None:
    """InputError when a camera's size is not its image's original size (a camera left at a
    model's internal resolution, or a catalogue of other images)."""
    for n, image_id in enumerate(cameras.image_ids.tolist()):
        entry = catalogue.get(image_id)
        if entry is None:
            raise InputError(
                f"embed/catalog.parquet: no entry for image {image_id}; rerun the pipeline"
            )
        name, w, h = entry
        if (int(cameras.width[n]), int(cameras.height[n])) != (w, h):
            raise InputError(
                f"bundle-adjust/cameras.parquet: image {image_id} ({name}) has a "
                f"{cameras.width[n]}x{cameras.height[n]} camera but the image is {w}x{h}; "
                f"cameras must be at the original resolution, {_RERUN_BA}"
            )
