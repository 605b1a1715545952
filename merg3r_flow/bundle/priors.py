"""Known intrinsics from the user: a COLMAP model or cameras file, or the images' EXIF.

- COLMAP model folder (``cameras`` and ``images``, text or binary): each image takes the camera
  of the model image with the same name (the catalogue path, else the file name when that is
  unique in the model). Every image must be covered.
- COLMAP cameras file (``cameras.txt``/``cameras.bin``, or a folder holding only one): with one
  camera, it applies to every image; with several, the images cannot be told apart (pass the
  model folder instead).
- ``exif``: the 35 mm-equivalent focal length (Exif tag FocalLengthIn35mmFilm, 0xA405) of every
  image, converted by the diagonal: ``f_px = f_35 * sqrt(W^2 + H^2) / sqrt(36^2 + 24^2)`` (the
  35 mm-equivalent is defined on the 36 x 24 mm frame's diagonal; for 3:2 images this is
  ``f_35 / 36 * W``), square pixels, principal point at the image centre, no distortion.

A camera of another size with the same aspect ratio is rescaled to the image; intrinsics are
returned in OpenCV pixel centres (COLMAP's principal point minus 0.5). Models with distortion
beyond ``k1`` are refused, and so is ``k1 != 0`` for the PINHOLE model.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from merg3r_flow.bundle.problem import KnownIntrinsics
from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import COLMAP_MODELS, K_from_colmap_camera

if TYPE_CHECKING:
    import pycolmap

EXIF_IFD = 0x8769
FOCAL_35MM_TAG = 0xA405
DIAGONAL_35MM = float(np.hypot(36.0, 24.0))


def _camera_intrinsics(
    camera: pycolmap.Camera, width: int, height: int, camera_model: str, where: str
) -> tuple[np.ndarray, float]:
    """K [3, 3] (OpenCV centres, the image's pixels) and k1 of a COLMAP camera."""
    model = camera.model.name
    if model not in COLMAP_MODELS:
        raise InputError(
            f"{where}: camera {camera.camera_id} has model {model}; use a pinhole or radial "
            "model (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV) or undistort"
        )
    params = np.asarray(camera.params, np.float64)
    extra = params[list(camera.extra_params_idxs())]
    k1 = float(extra[0]) if extra.size else 0.0
    if np.any(np.abs(extra[1:]) > 1e-12):
        raise InputError(
            f"{where}: camera {camera.camera_id} ({model}) has distortion beyond k1 "
            f"({extra.tolist()}); bundle-adjust models k1 only: undistort the images first"
        )
    if k1 != 0.0 and camera_model == "PINHOLE":
        raise InputError(
            f"{where}: camera {camera.camera_id} has radial distortion k1={k1:g}; use "
            "--camera-model SIMPLE_RADIAL"
        )
    cw, ch = int(camera.width), int(camera.height)
    if (cw, ch) != (width, height) and abs(cw * height - ch * width) > 1e-3 * cw * height:
        raise InputError(
            f"{where}: camera {camera.camera_id} is {cw}x{ch}, the image is {width}x{height} "
            "(another aspect ratio); give intrinsics of the original images"
        )
    K, _distortion = K_from_colmap_camera(camera, scale=width / cw)
    return K, k1


def _read_cameras_file(path: Path) -> pycolmap.Reconstruction:
    """A reconstruction holding only the cameras of a ``cameras.txt``/``.bin`` file."""
    import pycolmap

    ext = path.suffix
    if path.stem != "cameras" or ext not in (".txt", ".bin"):
        raise InputError(
            f"{path}: not a COLMAP cameras file; pass cameras.txt, cameras.bin or a model folder"
        )
    tmp = Path(tempfile.mkdtemp(prefix="merg3r-cameras-"))
    try:
        shutil.copyfile(path, tmp / path.name)
        for stem in ("images", "points3D"):
            (tmp / f"{stem}{ext}").write_bytes(b"" if ext == ".txt" else bytes(8))
        try:
            return pycolmap.Reconstruction(str(tmp))
        except Exception as exc:  # pycolmap raises several types for corrupt files
            raise InputError(f"{path}: cannot read the COLMAP cameras ({exc})") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def intrinsics_from_colmap(
    path: Path,
    names: list[str],
    width: np.ndarray,
    height: np.ndarray,
    camera_model: str,
) -> KnownIntrinsics:
    """Known intrinsics of the images ``names`` (catalogue paths, sizes [N]) from a COLMAP
    model folder or cameras file (see the module docstring).

    Raises:
        InputError: missing or unreadable file, images not covered, incompatible cameras.
    """
    from merg3r_flow.io.colmap import is_colmap_model, load_reconstruction

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: intrinsics_from not found; pass a COLMAP model folder, a "
                         "cameras.txt/.bin file, or 'exif'")  # fmt: skip
    if path.is_dir() and not is_colmap_model(path):
        files = [path / f"cameras{e}" for e in (".bin", ".txt") if (path / f"cameras{e}").is_file()]
        if not files:
            raise InputError(f"{path}: no COLMAP cameras.txt/.bin or model in this folder")
        path = files[0]
    n = len(names)
    if path.is_dir():
        rec = load_reconstruction(path)
        by_name = {img.name: img.camera_id for img in rec.images.values()}
        base: dict[str, list[int]] = {}
        for name, cid in by_name.items():
            base.setdefault(Path(name).name, []).append(cid)
        camera_ids = []
        missing = []
        for name in names:
            cid = by_name.get(name)
            if cid is None and len(base.get(Path(name).name, [])) == 1:
                cid = base[Path(name).name][0]
            if cid is None:
                missing.append(name)
            camera_ids.append(cid)
        if missing:
            raise InputError(
                f"{path}: the model has no image named like {len(missing)} of the {n} images "
                f"(e.g. {missing[0]}); it must cover every registered image"
            )
    else:
        rec = _read_cameras_file(path)
        if len(rec.cameras) != 1:
            raise InputError(
                f"{path}: {len(rec.cameras)} cameras and no images to tell which image uses "
                "which; pass the model folder (cameras + images) or a file with one camera"
            )
        camera_ids = [next(iter(rec.cameras))] * n
    K = np.zeros((n, 3, 3))
    k1 = np.zeros(n)
    for i, cid in enumerate(camera_ids):
        K[i], k1[i] = _camera_intrinsics(
            rec.cameras[cid], int(width[i]), int(height[i]), camera_model, str(path)
        )
    return KnownIntrinsics(K=K, k1=k1, source=str(path))


def exif_focal_35mm(path: Path) -> float | None:
    """The FocalLengthIn35mmFilm EXIF value of an image (mm), or None when absent or zero."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            value = im.getexif().get_ifd(EXIF_IFD).get(FOCAL_35MM_TAG)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the image's EXIF ({exc})") from exc
    try:
        f = float(value) if value is not None else 0.0
    except (TypeError, ValueError):
        return None
    return f if f > 0 and np.isfinite(f) else None


def intrinsics_from_exif(
    paths: list[Path], width: np.ndarray, height: np.ndarray
) -> KnownIntrinsics:
    """Known intrinsics of images [N] from their 35 mm-equivalent focal length (see the module
    docstring); ``width``/``height`` [N] are the image sizes after EXIF orientation.

    Raises:
        InputError: an image has no FocalLengthIn35mmFilm tag.
    """
    n = len(paths)
    K = np.zeros((n, 3, 3))
    missing = []
    for i, path in enumerate(paths):
        f35 = exif_focal_35mm(path)
        if f35 is None:
            missing.append(path)
            continue
        w, h = float(width[i]), float(height[i])
        f = f35 * float(np.hypot(w, h)) / DIAGONAL_35MM
        K[i] = [[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]]
    if missing:
        raise InputError(
            f"{len(missing)} of {n} images have no EXIF FocalLengthIn35mmFilm (e.g. "
            f"{missing[0]}); pass a COLMAP model with intrinsics_from, or leave it unset"
        )
    return KnownIntrinsics(K=K, k1=np.zeros(n), source="exif")
