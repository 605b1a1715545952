"""Read and write COLMAP sparse models (text or binary) as a :class:`CameraSet`.

Conventions: a :class:`CameraSet` keeps OpenCV pixel centres (the centre of the top-left pixel
is (0, 0)); COLMAP puts that centre at (0.5, 0.5). So the principal point gets ``+0.5`` when
writing and ``-0.5`` when reading (the converters of :mod:`merg3r_flow.geometry.cameras`).
Poses are ``cam_from_world`` in both, with the same (OpenCV) camera axes, so they are copied
unchanged.

Camera models read: ``SIMPLE_PINHOLE``, ``PINHOLE``, ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``;
their distortion maps onto OpenCV's ``(k1, k2, p1, p2)`` exactly (COLMAP's radial models are
OpenCV's model with the missing coefficients zero). Written models are ``PINHOLE`` when a
camera's distortion is all zero and ``OPENCV`` otherwise, one COLMAP camera per image.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import (
    COLMAP_MODELS,
    CameraSet,
    K_from_colmap_camera,
    colmap_params_from_K,
)

if TYPE_CHECKING:
    import pycolmap

#: File stems of a COLMAP 4 model (older models lack rigs and frames).
MODEL_STEMS: tuple[str, ...] = ("cameras", "images", "points3D", "rigs", "frames")

#: COLMAP camera models this reader understands.
SUPPORTED_MODELS: tuple[str, ...] = COLMAP_MODELS


def is_colmap_model(path: Path) -> bool:
    """Whether ``path`` is a folder holding a COLMAP model (``cameras`` and ``images``, text or
    binary)."""
    path = Path(path)
    return any(
        (path / f"cameras{ext}").is_file() and (path / f"images{ext}").is_file()
        for ext in (".txt", ".bin")
    )


def _check_model(model: str, where: str) -> None:
    """InputError when a COLMAP camera model is not one of :data:`SUPPORTED_MODELS`."""
    if model not in SUPPORTED_MODELS:
        raise InputError(
            f"{where}: COLMAP camera model {model} is not supported; use one of "
            f"{', '.join(SUPPORTED_MODELS)} (undistort the images with COLMAP first)"
        )


def load_reconstruction(path: Path) -> pycolmap.Reconstruction:
    """Load a COLMAP model folder with pycolmap; :class:`InputError` when missing or unreadable."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise InputError(
            f"{path}: COLMAP model folder not found; pass a folder with cameras/images"
        )
    if not is_colmap_model(path):
        raise InputError(
            f"{path}: no COLMAP model here (need cameras.txt+images.txt or cameras.bin+images.bin)"
        )
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises several exception types for corrupt files
        raise InputError(f"{path}: cannot read the COLMAP model ({exc}); is it truncated?") from exc


def cameras_from_reconstruction(rec: pycolmap.Reconstruction, where: str = "model") -> CameraSet:
    """The registered images of a pycolmap reconstruction as a :class:`CameraSet`, in image-id
    order; the principal point moves from COLMAP to OpenCV pixel centres (``-0.5``)."""
    names: list[str] = []
    poses: list[np.ndarray] = []
    Ks: list[np.ndarray] = []
    dists: list[np.ndarray] = []
    widths: list[int] = []
    heights: list[int] = []
    for image_id in sorted(rec.images):
        image = rec.images[image_id]
        if not image.has_pose:
            continue
        camera = rec.cameras[image.camera_id]
        _check_model(camera.model.name, where)
        K, dist = K_from_colmap_camera(camera)
        names.append(image.name)
        poses.append(np.asarray(image.cam_from_world().matrix(), np.float64))
        Ks.append(K)
        dists.append(dist)
        widths.append(int(camera.width))
        heights.append(int(camera.height))
    n = len(names)
    return CameraSet(
        names=tuple(names),
        cam_from_world=np.asarray(poses).reshape(n, 3, 4),
        K=np.asarray(Ks).reshape(n, 3, 3),
        width=np.asarray(widths, np.int64),
        height=np.asarray(heights, np.int64),
        distortion=np.asarray(dists).reshape(n, 4),
    )


def read_colmap_model(path: Path) -> tuple[CameraSet, np.ndarray | None]:
    """Read a COLMAP model folder (text or binary).

    Args:
        path: folder with ``cameras``/``images``/``points3D`` (``.txt`` or ``.bin``).

    Returns:
        ``(cameras, points)``: the registered images in image-id order, with K in OpenCV pixel
        centres (COLMAP's principal point minus 0.5) and distortion ``(k1, k2, p1, p2)``; and
        the 3D points ``[P, 3]`` float64 in world units (point-id order), or ``None`` when the
        model has no points.

    Raises:
        InputError: the folder or model is missing or unreadable, or a camera model is not one
            of :data:`SUPPORTED_MODELS`.
    """
    path = Path(path)
    rec = load_reconstruction(path)
    cameras = cameras_from_reconstruction(rec, where=str(path))
    if rec.num_points3D() == 0:
        return cameras, None
    ids = sorted(rec.points3D)
    points = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    return cameras, points


def _check_points(points: np.ndarray | None, colors: np.ndarray | None) -> None:
    if points is None:
        if colors is not None:
            raise ValueError("write_colmap_model: colors given without points")
        return
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"write_colmap_model: points must be [P, 3], got {points.shape}")
    if colors is not None and colors.shape != points.shape:
        raise ValueError(
            f"write_colmap_model: colors must be [P, 3] like points, got {colors.shape}"
        )


def build_reconstruction(
    cameras: CameraSet,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
) -> pycolmap.Reconstruction:
    """A pycolmap reconstruction of ``cameras`` (one camera, rig and frame per image; image,
    camera, rig and frame ids ``1..N`` in ``cameras`` order) and optional ``points`` [P, 3]
    with ``colors`` [P, 3] uint8 (grey 128 when absent) and empty tracks."""
    import pycolmap

    _check_points(points, colors)
    rec = pycolmap.Reconstruction()
    for i, name in enumerate(cameras.names):
        ident = i + 1
        dist = cameras.distortion[i]
        model = "OPENCV" if np.any(dist != 0.0) else "PINHOLE"
        params = colmap_params_from_K(model, cameras.K[i], dist)
        camera = pycolmap.Camera(
            model=model,
            width=int(cameras.width[i]),
            height=int(cameras.height[i]),
            params=np.asarray(params, np.float64),
            camera_id=ident,
        )
        rec.add_camera(camera)
        rig = pycolmap.Rig(rig_id=ident)
        rig.add_ref_sensor(camera.sensor_id)
        rec.add_rig(rig)
        frame = pycolmap.Frame(frame_id=ident, rig_id=ident)
        pose = cameras.cam_from_world[i]
        frame.rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.ascontiguousarray(pose[:, :3])),
            np.ascontiguousarray(pose[:, 3]),
        )
        image = pycolmap.Image(name=name, camera_id=ident, image_id=ident, frame_id=ident)
        frame.add_data_id(image.data_id)
        rec.add_frame(frame)
        rec.add_image(image)
    if points is not None:
        pts = np.asarray(points, np.float64)
        rgb = (
            np.full(pts.shape, 128, np.uint8)
            if colors is None
            else np.clip(np.asarray(colors), 0, 255).astype(np.uint8)
        )
        for xyz, color in zip(pts, rgb, strict=True):
            rec.add_point3D(xyz, pycolmap.Track(), color)
    return rec


def _replace_model_files(tmp: Path, path: Path, written_ext: str) -> None:
    """Move the model files of ``tmp`` into ``path`` one by one (each ``os.replace`` is atomic)
    and delete the same model's files in the other format, which readers would prefer."""
    other = ".bin" if written_ext == ".txt" else ".txt"
    for stem in MODEL_STEMS:
        src = tmp / f"{stem}{written_ext}"
        if src.is_file():
            os.replace(src, path / src.name)
        stale = path / f"{stem}{other}"
        if stale.is_file():
            stale.unlink()


def write_colmap_model(
    path: Path,
    cameras: CameraSet,
    *,
    binary: bool = False,
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
) -> None:
    """Write ``cameras`` (and optional points) as a COLMAP model in folder ``path``.

    Args:
        path: output folder, created when missing; other files in it are left alone, except the
            model's files in the other format (``.bin`` when writing text and vice versa),
            which are removed so that readers see this model.
        cameras: poses ``cam_from_world`` and K in OpenCV pixel centres; the written principal
            point is ``K[:2, 2] + 0.5`` (COLMAP centres). ``PINHOLE`` when a camera's
            distortion is zero, ``OPENCV`` (fx, fy, cx, cy, k1, k2, p1, p2) otherwise.
        binary: write ``.bin`` files instead of ``.txt``.
        points: optional [P, 3] world points, written to points3D with empty tracks.
        colors: optional [P, 3] uint8 colours of ``points``.

    Each file is written into a temporary folder inside ``path`` and moved into place with
    ``os.replace``, so a crash never leaves a half-written file.
    """
    path = Path(path)
    rec = build_reconstruction(cameras, points, colors)
    path.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".colmap-tmp-", dir=path))
    try:
        if binary:
            rec.write_binary(str(tmp))
        else:
            rec.write_text(str(tmp))
        _replace_model_files(tmp, path, ".bin" if binary else ".txt")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def colmap_project(rec: pycolmap.Reconstruction, image_name: str, points: np.ndarray) -> np.ndarray:
    """Project world ``points`` [P, 3] into the image named ``image_name`` with COLMAP's own
    camera model; returns [P, 2] pixels in COLMAP pixel centres (top-left centre (0.5, 0.5))."""
    image = rec.find_image_with_name(image_name)
    if image is None:
        raise KeyError(f"image {image_name} not in reconstruction")
    camera = rec.cameras[image.camera_id]
    pose = np.asarray(image.cam_from_world().matrix())
    cam = np.asarray(points, np.float64) @ pose[:, :3].T + pose[:, 3]
    return np.asarray(camera.img_from_cam(cam), np.float64)
