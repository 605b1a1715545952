"""Read and write NeRF / instant-ngp ``transforms.json`` camera files.

Format: ``frames[i].transform_matrix`` is the 4x4 camera-to-world matrix in OpenGL camera axes
(x right, y up, z backward). Converted to the project convention by flipping the y and z
camera axes (``world_from_cam_cv = world_from_cam_gl @ diag(1, -1, -1, 1)``) and inverting.

Intrinsics, from the top level or overridden per frame:

- instant-ngp: ``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h`` and distortion ``k1``, ``k2``,
  ``p1``, ``p2``. instant-ngp's principal point is the one COLMAP reports (its ``colmap2nerf``
  copies it), i.e. COLMAP pixel centres, so ``cx - 0.5`` / ``cy - 0.5`` is stored.
- NeRF synthetic: ``camera_angle_x`` (horizontal field of view, radians; optional
  ``camera_angle_y``): ``fx = w / (2 tan(camera_angle_x / 2))``, ``fy = fx`` unless
  ``camera_angle_y`` is given; the image size comes from the image file when ``w``/``h`` are
  absent.
- A missing principal point is the image centre: ``((w - 1) / 2, (h - 1) / 2)`` in OpenCV
  pixel centres.

Image names are the base names of ``file_path``; when ``file_path`` has no extension (NeRF
synthetic writes ``./train/r_0``) the extension of the image found next to the json is added.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import (
    CameraSet,
    colmap_from_opencv_K,
    opencv_from_colmap_pixels,
)

#: OpenGL <-> OpenCV camera axes (flip y and z); its own inverse.
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])

_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG", ".exr", ".webp")
_UNSUPPORTED_DIST = ("k3", "k4", "k5", "k6", "p3")


def _resolve_image(root: Path, file_path: str) -> tuple[str, Path | None]:
    """Image name and file (``None`` when not on disk) of a frame's ``file_path``."""
    rel = Path(file_path)
    candidate = root / rel
    if candidate.suffix and candidate.is_file():
        return rel.name, candidate
    for ext in _IMAGE_EXTS:
        with_ext = candidate.with_name(candidate.name + ext)
        if with_ext.is_file():
            return with_ext.name, with_ext
    return rel.name, None


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return int(im.size[0]), int(im.size[1])


def _get(frame: dict[str, Any], meta: dict[str, Any], key: str) -> Any:
    return frame[key] if key in frame else meta.get(key)


def read_transforms_json(path: Path) -> CameraSet:
    """Cameras of a ``transforms.json`` file (NeRF synthetic or instant-ngp).

    Args:
        path: the json file, or a folder holding ``transforms.json`` (or
            ``transforms_train.json``).

    Returns:
        A :class:`CameraSet` in file order: ``cam_from_world`` OpenCV axes, K in OpenCV pixel
        centres, distortion (k1, k2, p1, p2).

    Raises:
        InputError: missing/unparsable file, no frames, missing intrinsics or image size,
            unsupported distortion (k3, k4, fisheye), or a singular transform.
    """
    path = Path(path)
    if path.is_dir():
        for name in ("transforms.json", "transforms_train.json"):
            if (path / name).is_file():
                path = path / name
                break
        else:
            raise InputError(f"{path}: no transforms.json in this folder")
    if not path.is_file():
        raise InputError(f"{path}: transforms.json not found")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot parse transforms json ({exc})") from exc
    frames = meta.get("frames") if isinstance(meta, dict) else None
    if not frames:
        raise InputError(f"{path}: no 'frames' list; is this a NeRF/instant-ngp transforms file?")
    model = str(meta.get("camera_model", "OPENCV")).upper()
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        raise InputError(f"{path}: camera_model {model} is not supported (pinhole/OPENCV only)")

    names: list[str] = []
    poses: list[np.ndarray] = []
    Ks: list[np.ndarray] = []
    dists: list[np.ndarray] = []
    widths: list[int] = []
    heights: list[int] = []
    for i, frame in enumerate(frames):
        where = f"{path}: frame {i}"
        if "file_path" not in frame or "transform_matrix" not in frame:
            raise InputError(f"{where} lacks file_path or transform_matrix")
        name, image_file = _resolve_image(path.parent, str(frame["file_path"]))
        w, h = _get(frame, meta, "w"), _get(frame, meta, "h")
        if w is None or h is None:
            if image_file is None:
                raise InputError(f"{where}: no w/h in the json and image {name} not found")
            w, h = _image_size(image_file)
        w, h = int(w), int(h)
        fx, fy = _get(frame, meta, "fl_x"), _get(frame, meta, "fl_y")
        angle_x, angle_y = _get(frame, meta, "camera_angle_x"), _get(frame, meta, "camera_angle_y")
        if fx is None and angle_x is not None:
            fx = 0.5 * w / math.tan(0.5 * float(angle_x))
        if fy is None and angle_y is not None:
            fy = 0.5 * h / math.tan(0.5 * float(angle_y))
        if fx is None and fy is None:
            raise InputError(f"{where}: no focal length (fl_x/fl_y or camera_angle_x)")
        fx = float(fy if fx is None else fx)
        fy = float(fx if fy is None else fy)
        cx, cy = _get(frame, meta, "cx"), _get(frame, meta, "cy")
        cx = (w - 1) / 2.0 if cx is None else float(opencv_from_colmap_pixels(float(cx)))
        cy = (h - 1) / 2.0 if cy is None else float(opencv_from_colmap_pixels(float(cy)))
        for key in _UNSUPPORTED_DIST:
            if float(_get(frame, meta, key) or 0.0) != 0.0:
                raise InputError(f"{where}: distortion {key} is not supported (k1,k2,p1,p2 only)")
        if bool(_get(frame, meta, "is_fisheye")):
            raise InputError(f"{where}: fisheye cameras are not supported")
        dist = np.array([float(_get(frame, meta, k) or 0.0) for k in ("k1", "k2", "p1", "p2")])
        M = np.asarray(frame["transform_matrix"], np.float64)
        if M.shape == (3, 4):
            M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise InputError(f"{where}: transform_matrix must be a finite 4x4 matrix")
        world_from_cam = M @ GL_FROM_CV
        Rwc = world_from_cam[:3, :3]
        if abs(np.linalg.det(Rwc) - 1.0) > 1e-3:
            raise InputError(f"{where}: transform_matrix rotation is not orthonormal")
        R = Rwc.T
        t = -R @ world_from_cam[:3, 3]
        names.append(name)
        poses.append(np.concatenate([R, t[:, None]], axis=1))
        Ks.append(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]))
        dists.append(dist)
        widths.append(w)
        heights.append(h)
    if len(set(names)) != len(names):
        raise InputError(f"{path}: image names (base names of file_path) are not unique")
    return CameraSet(
        names=tuple(names),
        cam_from_world=np.asarray(poses),
        K=np.asarray(Ks),
        width=np.asarray(widths),
        height=np.asarray(heights),
        distortion=np.asarray(dists),
    )


#: the intrinsics keys of a frame; each is written once at the top level when every frame has the
#: same value, else on every frame (nerfstudio reads a key from the top level when it is there).
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
#: the distortion keys, top level or per frame together (nerfstudio reads them from the top level
#: as soon as one of them is there).
_DISTORTION_KEYS = ("k1", "k2", "p1", "p2")


def write_transforms_json(
    path: Path,
    cameras: CameraSet,
    *,
    image_dir: str = "images",
    ply_file_path: str | None = None,
) -> None:
    """Write ``cameras`` as a nerfstudio / instant-ngp ``transforms.json``.

    ``camera_model`` is ``OPENCV``. Each frame gets ``file_path = image_dir/name`` (relative to
    the json; the name may hold sub-folders) and ``transform_matrix``: camera-to-world with
    OpenGL / Blender camera axes (x right, y up, z backward), i.e. ``world_from_cam`` of the
    OpenCV camera times ``diag(1, -1, -1, 1)``; the world frame is left as it is (no axis swap,
    no ``applied_transform``), so that points in the model's world (``ply_file_path``) need no
    change. Intrinsics ``fl_x``, ``fl_y``, ``cx``, ``cy`` (COLMAP pixel centres: OpenCV + 0.5,
    which is nerfstudio's convention of a ray through pixel (i, j) at (i + 0.5, j + 0.5)),
    ``w``, ``h`` are written once at the top level where all frames agree, per frame where
    they differ; distortion ``k1``, ``k2``, ``p1``, ``p2`` likewise, as a group.
    ``ply_file_path`` (relative to the json), when given, names the sparse points for
    nerfstudio's Gaussian splatting initialisation. Written atomically (temporary sibling,
    then ``os.replace``).
    """
    path = Path(path)
    frames = []
    wfc = cameras.world_from_cam()
    for i, name in enumerate(cameras.names):
        M = np.eye(4)
        M[:3] = wfc[i]
        K = colmap_from_opencv_K(cameras.K[i])  # instant-ngp's centres are COLMAP's
        k1, k2, p1, p2 = (float(v) for v in cameras.distortion[i])
        frames.append(
            {
                "file_path": f"{image_dir}/{name}" if image_dir else name,
                "transform_matrix": (M @ GL_FROM_CV).tolist(),
                "fl_x": float(K[0, 0]),
                "fl_y": float(K[1, 1]),
                "cx": float(K[0, 2]),
                "cy": float(K[1, 2]),
                "w": int(cameras.width[i]),
                "h": int(cameras.height[i]),
                "k1": k1,
                "k2": k2,
                "p1": p1,
                "p2": p2,
            }
        )
    meta: dict[str, Any] = {"camera_model": "OPENCV"}
    for keys in (*((k,) for k in _INTRINSIC_KEYS), _DISTORTION_KEYS):
        if frames and all(f[k] == frames[0][k] for f in frames for k in keys):
            for k in keys:
                meta[k] = frames[0][k]
            for f in frames:
                for k in keys:
                    del f[k]
    if ply_file_path is not None:
        meta["ply_file_path"] = ply_file_path
    meta["frames"] = frames
    text = json.dumps(meta, indent=2)
    from merg3r_flow.store import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(text)
