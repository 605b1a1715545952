"""The refined cameras, images with their keypoints, and points3D with tracks, as a COLMAP model.

Ids: COLMAP image id and frame id = catalogue image id + 1; point3D id = BA track id + 1;
camera ids ``1..C`` in order of first use (ascending image id), one rig per camera (with that
camera as its only, reference sensor). Pixels: COLMAP puts the centre of the top-left pixel at
(0.5, 0.5), so principal points and 2D points are written ``+0.5`` from the BA's OpenCV
centres (by :mod:`merg3r_flow.geometry.cameras`). Poses ``cam_from_world`` are copied
unchanged (same OpenCV camera axes).

Cameras: images whose BA intrinsics group (``camera_id``), size and intrinsics are identical
share one COLMAP camera (unless ``per_image``). Models (``camera_model``):

- ``auto``: what the BA refined: PINHOLE (fx, fy, cx, cy), or SIMPLE_RADIAL (f, cx, cy, k)
  when the BA camera is SIMPLE_RADIAL or has a non-zero k1;
- ``PINHOLE`` / ``SIMPLE_PINHOLE``: refuse a camera with k1 != 0 (its distortion would be
  lost); ``SIMPLE_PINHOLE`` and ``SIMPLE_RADIAL`` take ``f = (fx + fy) / 2`` and refuse
  ``|fx - fy| > FOCAL_TOLERANCE * f``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.export.inputs import BundleAdjusted, RefinedCameras
from merg3r_flow.geometry.cameras import colmap_from_opencv_pixels, colmap_params_from_K

if TYPE_CHECKING:
    import pycolmap

CameraModel = Literal["auto", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL"]
KeypointMode = Literal["observed", "all"]

#: largest relative |fx - fy| a single-focal model accepts.
FOCAL_TOLERANCE = 1e-2
#: largest |observation - keypoint| (pixels) accepted between BA observations and features.zarr.
KEYPOINT_TOLERANCE = 1e-3


@dataclass(frozen=True)
class ColmapCamera:
    """One COLMAP camera: id, model name, size (pixels), params (COLMAP pixel centres)."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class ModelCounts:
    """What :func:`build_model` put in the model."""

    cameras: int
    images: int
    points: int
    observations: int
    points2d: int
    points_without_observations: int


def colmap_intrinsics(
    K: np.ndarray, k1: float, ba_model: str, requested: CameraModel, where: str
) -> tuple[str, tuple[float, ...]]:
    """(COLMAP model, params with COLMAP centres) of one BA camera; see the module doc.

    Raises:
        ConfigError: the requested model cannot represent the camera.
        InputError: the camera has skew, or a non-positive focal length.
    """
    fx, fy, skew = float(K[0, 0]), float(K[1, 1]), float(K[0, 1])
    if not (fx > 0 and fy > 0):
        raise InputError(f"{where}: focal lengths {fx}, {fy} are not positive")
    if abs(skew) > 1e-9 * fx:
        raise InputError(f"{where}: K has skew {skew}; COLMAP's pinhole models cannot hold it")
    distorted = ba_model == "SIMPLE_RADIAL" or k1 != 0.0
    model = requested
    if requested == "auto":
        model = "SIMPLE_RADIAL" if distorted else "PINHOLE"
    if model in ("PINHOLE", "SIMPLE_PINHOLE") and k1 != 0.0:
        raise ConfigError(
            f"camera_model {model}: {where} has radial distortion k1={k1:.3g} that it would "
            "drop; use camera_model auto or SIMPLE_RADIAL"
        )
    if model != "PINHOLE":
        f = 0.5 * (fx + fy)
        if abs(fx - fy) > FOCAL_TOLERANCE * f:
            raise ConfigError(
                f"camera_model {model}: {where} has fx={fx:.2f} and fy={fy:.2f}, too different "
                "for one focal length; use camera_model auto or PINHOLE"
            )
    if model not in ("PINHOLE", "SIMPLE_PINHOLE"):
        model = "SIMPLE_RADIAL"
    distortion = (float(k1), 0.0, 0.0, 0.0) if model == "SIMPLE_RADIAL" else None
    return model, colmap_params_from_K(model, K, distortion)


def group_cameras(
    cameras: RefinedCameras, requested: CameraModel = "auto", per_image: bool = False
) -> tuple[list[ColmapCamera], np.ndarray]:
    """The COLMAP cameras and [N] the camera id (``1..C``) of each BA camera row."""
    out: list[ColmapCamera] = []
    seen: dict[tuple, int] = {}
    camera_of = np.zeros(len(cameras), np.int64)
    for n in range(len(cameras)):
        where = f"image {int(cameras.image_ids[n])}"
        model, params = colmap_intrinsics(
            cameras.K[n], float(cameras.k1[n]), cameras.model[n], requested, where
        )
        w, h = int(cameras.width[n]), int(cameras.height[n])
        group = int(cameras.camera_id[n])
        key = (n,) if per_image or group < 0 else (group, w, h, model, params)
        if key not in seen:
            seen[key] = len(out) + 1
            out.append(ColmapCamera(len(out) + 1, model, w, h, params))
        camera_of[n] = seen[key]
    return out, camera_of


def _points2d(
    image_id: int,
    keypoint_id: np.ndarray,
    xy: np.ndarray,
    mode: KeypointMode,
    keypoints_of: Callable[[int], np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(points2D [K, 2] OpenCV centres, [M] point2D index of each kept observation)."""
    if mode == "observed":
        return xy, np.arange(len(xy), dtype=np.int64)
    if keypoints_of is None:
        raise ValueError("keypoints 'all' needs the feature keypoints")
    kps = np.asarray(keypoints_of(image_id), np.float64).reshape(-1, 2)
    if keypoint_id.size:
        if int(keypoint_id.max()) >= len(kps):
            raise InputError(
                f"embed/features.zarr: image {image_id} has {len(kps)} keypoints but the BA "
                f"observes keypoint {int(keypoint_id.max())}; rerun match and later stages"
            )
        gap = float(np.abs(kps[keypoint_id] - xy).max())
        if gap > KEYPOINT_TOLERANCE:
            raise InputError(
                f"embed/features.zarr: keypoints of image {image_id} differ from the BA "
                f"observations by {gap:.3g} px; rerun match and later stages"
            )
    return kps, keypoint_id


def build_model(
    bundle: BundleAdjusted,
    names: dict[int, str],
    *,
    camera_model: CameraModel = "auto",
    per_image: bool = False,
    keypoints: KeypointMode = "observed",
    keypoints_of: Callable[[int], np.ndarray] | None = None,
) -> tuple[pycolmap.Reconstruction, ModelCounts]:
    """A pycolmap reconstruction of the registered BA cameras and the BA points.

    Args:
        bundle: the bundle-adjust tables (:func:`merg3r_flow.export.inputs.read_bundle`).
        names: catalogue image id -> image name (relpath) written in the model.
        camera_model: see the module doc.
        per_image: one COLMAP camera per image even where the BA shared intrinsics.
        keypoints: ``observed``: each image's points2D are its kept observations (by keypoint
            id); ``all``: all its keypoints of ``features.zarr`` (point2D index = keypoint id),
            the observed ones linked to their point3D.
        keypoints_of: image id -> [K, 2] keypoints (original pixels, OpenCV centres); needed
            for ``all``.

    Returns:
        the reconstruction (every image registered, each kept observation a track element
        whose point2D holds its point3D id) and its counts. BA points without a kept
        observation are left out (counted).

    Raises:
        InputError: an image has no catalogue name; features disagree with the observations.
        ConfigError: ``camera_model`` cannot represent a camera.
    """
    import pycolmap

    cams, obs, pts = bundle.cameras, bundle.observations, bundle.points
    colmap_cameras, camera_of = group_cameras(cams, camera_model, per_image)
    rec = pycolmap.Reconstruction()
    for cam in colmap_cameras:
        camera = pycolmap.Camera(
            model=cam.model,
            width=cam.width,
            height=cam.height,
            params=np.asarray(cam.params, np.float64),
            camera_id=cam.camera_id,
        )
        rec.add_camera(camera)
        rig = pycolmap.Rig(rig_id=cam.camera_id)
        rig.add_ref_sensor(camera.sensor_id)
        rec.add_rig(rig)

    # kept observations are sorted by (image, keypoint): one block per image
    bounds = np.searchsorted(obs.image_id, cams.image_ids, side="left")
    ends = np.searchsorted(obs.image_id, cams.image_ids, side="right")
    point2d_of_obs = np.zeros(len(obs), np.int64)
    n_points2d = 0
    for n, image_id in enumerate(cams.image_ids.tolist()):
        if image_id not in names:
            raise InputError(
                f"embed/catalog.parquet: no entry for image {image_id}; rerun the pipeline"
            )
        lo, hi = int(bounds[n]), int(ends[n])
        xy, idx = _points2d(image_id, obs.keypoint_id[lo:hi], obs.xy[lo:hi], keypoints,
                            keypoints_of)  # fmt: skip
        point2d_of_obs[lo:hi] = idx
        n_points2d += len(xy)
        ident = image_id + 1
        pose = cams.cam_from_world[n]
        frame = pycolmap.Frame(frame_id=ident, rig_id=int(camera_of[n]))
        frame.rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.ascontiguousarray(pose[:, :3])),
            np.ascontiguousarray(pose[:, 3]),
        )
        image = pycolmap.Image(
            name=names[image_id],
            keypoints=np.ascontiguousarray(colmap_from_opencv_pixels(xy), np.float64).reshape(
                -1, 2
            ),
            camera_id=int(camera_of[n]),
            image_id=ident,
        )
        image.frame_id = ident
        frame.add_data_id(image.data_id)
        rec.add_frame(frame)
        rec.add_image(image)

    # points3D: one per BA point with kept observations (tracks grouped by track id)
    by_track = np.argsort(obs.track_id, kind="stable")
    tracks = obs.track_id[by_track]
    starts = np.searchsorted(tracks, pts.track_id, side="left")
    stops = np.searchsorted(tracks, pts.track_id, side="right")
    written = 0
    for p in range(len(pts)):
        lo, hi = int(starts[p]), int(stops[p])
        if hi == lo:
            continue
        sel = by_track[lo:hi]
        track = pycolmap.Track()
        for image_id, idx in zip(obs.image_id[sel].tolist(), point2d_of_obs[sel].tolist(),
                                 strict=True):  # fmt: skip
            track.add_element(image_id + 1, idx)
        point = pycolmap.Point3D()
        point.xyz = pts.xyz[p]
        point.color = pts.rgb[p]
        point.error = float(pts.mean_error[p])
        point.track = track
        rec.add_point3D_with_id(int(pts.track_id[p]) + 1, point)
        written += 1
    counts = ModelCounts(
        cameras=len(colmap_cameras),
        images=len(cams),
        points=written,
        observations=len(obs),
        points2d=n_points2d,
        points_without_observations=len(pts) - written,
    )
    return rec, counts


def write_model(
    rec: pycolmap.Reconstruction, root: Path, *, binary: bool = True, subdir: str = "0"
) -> Path:
    """Write ``rec`` to ``root/subdir`` (``.bin`` or ``.txt`` files), atomically.

    The whole ``root`` folder is built in a temporary sibling and renamed into place, so a
    crash leaves the previous model (or none) and never a mix of two. Returns ``root/subdir``.
    """
    from merg3r_flow.store import atomic_path

    if not binary:
        check_text_names([image.name for image in rec.images.values()])
    root = Path(root)
    with atomic_path(root) as tmp:
        model = tmp / subdir
        model.mkdir(parents=True)
        if binary:
            rec.write_binary(str(model))
        else:
            rec.write_text(str(model))
    return root / subdir


def check_text_names(names: list[str]) -> None:
    """InputError when an image name cannot be written to COLMAP's text format (its
    ``images.txt`` separates fields by spaces, so a name with whitespace would not read back)."""
    from merg3r_flow.errors import InputError, option_hint

    bad = [n for n in names if any(c.isspace() for c in n)]
    if bad:
        more = f" and {len(bad) - 1} more" if len(bad) > 1 else ""
        raise InputError(
            f"COLMAP's text format cannot hold image names with spaces ({bad[0]!r}{more}); "
            f"pass {option_hint('export', 'model_format', 'binary')} (the default) or rename "
            "the images"
        )
