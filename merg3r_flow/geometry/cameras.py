"""A set of pinhole cameras in the project's conventions.

Conventions (fixed for the whole project):
- ``cam_from_world`` is the world-to-camera transform ``[R | t]`` (3x4):
  ``x_cam = R @ x_world + t``.
- Camera axes are OpenCV's: x right, y down, z forward.
- Intrinsics ``K`` are in pixels of the stated ``width`` x ``height`` image, with the
  pixel-centre convention of OpenCV (the centre of the top-left pixel is (0, 0)).
  COLMAP (its model files, databases and estimators) puts that centre at (0.5, 0.5).
- Depth is z-depth (the z coordinate in the camera frame), not ray length.

This module owns camera models and ``K``: the one place where pixel coordinates move between
OpenCV and COLMAP centres (:func:`colmap_from_opencv_pixels` / :func:`opencv_from_colmap_pixels`,
and for intrinsics :func:`colmap_from_opencv_K` / :func:`opencv_from_colmap_K`), and the
converters between a COLMAP camera (model name + params) and ``(K, distortion)`` in the
project's conventions (:func:`K_from_colmap_params`, :func:`K_from_colmap_camera`,
:func:`colmap_params_from_K`). Call the shift only at the COLMAP boundary (reading or writing
COLMAP models and databases, calling pycolmap); everything else stays in OpenCV centres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

#: COLMAP's pixel coordinates minus OpenCV's for the same image point (COLMAP puts the centre
#: of the top-left pixel at (0.5, 0.5), OpenCV at (0, 0)); the same on both axes.
COLMAP_PIXEL_SHIFT = 0.5

#: The COLMAP camera models converted here, with the order of their ``params`` (COLMAP
#: centres). Their distortion is OpenCV's ``(k1, k2, p1, p2)`` with the missing ones zero.
COLMAP_CAMERA_PARAMS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}

#: Names of :data:`COLMAP_CAMERA_PARAMS`.
COLMAP_MODELS: tuple[str, ...] = tuple(COLMAP_CAMERA_PARAMS)

#: Which of the distortion coefficients ``(k1, k2, p1, p2)`` each model has.
_DISTORTION_OF: dict[str, int] = {
    "SIMPLE_PINHOLE": 0,
    "PINHOLE": 0,
    "SIMPLE_RADIAL": 1,
    "RADIAL": 2,
    "OPENCV": 4,
}


def colmap_from_opencv_pixels(xy: ArrayLike) -> np.ndarray:
    """Pixel coordinates in COLMAP centres of pixel coordinates in OpenCV centres.

    Args:
        xy: [..., 2] image points (x, y) in pixels, OpenCV centres (the centre of the top-left
            pixel is (0, 0)); any array of pixel coordinates works, e.g. a principal point.

    Returns:
        a new array ``xy + COLMAP_PIXEL_SHIFT`` of the same shape; float32 stays float32,
        integers become float64.
    """
    return np.asarray(xy) + COLMAP_PIXEL_SHIFT


def opencv_from_colmap_pixels(xy: ArrayLike) -> np.ndarray:
    """Pixel coordinates in OpenCV centres of pixel coordinates in COLMAP centres.

    Args:
        xy: [..., 2] image points (x, y) in pixels, COLMAP centres (the centre of the top-left
            pixel is (0.5, 0.5)).

    Returns:
        a new array ``xy - COLMAP_PIXEL_SHIFT`` of the same shape (dtype as in
        :func:`colmap_from_opencv_pixels`).
    """
    return np.asarray(xy) - COLMAP_PIXEL_SHIFT


def colmap_from_opencv_K(K: ArrayLike) -> np.ndarray:
    """[..., 3, 3] intrinsics mapping onto COLMAP pixel centres, from ``K`` [..., 3, 3] in
    OpenCV centres (a new float64 array).

    Only the principal point moves (by :func:`colmap_from_opencv_pixels`): ``K``'s last row must
    be ``(0, 0, 1)``, so that ``K @ x`` shifts by exactly the principal point's shift.
    """
    out = np.array(K, np.float64)
    out[..., :2, 2] = colmap_from_opencv_pixels(out[..., :2, 2])
    return out


def opencv_from_colmap_K(K: ArrayLike) -> np.ndarray:
    """[..., 3, 3] intrinsics in OpenCV pixel centres from ``K`` [..., 3, 3] in COLMAP centres
    (a new float64 array; the inverse of :func:`colmap_from_opencv_K`)."""
    out = np.array(K, np.float64)
    out[..., :2, 2] = opencv_from_colmap_pixels(out[..., :2, 2])
    return out


def K_from_colmap_params(
    model: str, params: ArrayLike, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """``(K, distortion)`` in the project's conventions of a COLMAP camera.

    Args:
        model: a COLMAP model name of :data:`COLMAP_MODELS`.
        params: the camera's parameters in COLMAP's order (:data:`COLMAP_CAMERA_PARAMS`),
            pixels of the camera's size with COLMAP centres.
        scale: the size of the image the intrinsics are for over the camera's size (the same
            factor on both axes); applied in COLMAP centres, where a resize is a pure scaling of
            focal lengths and principal point.

    Returns:
        ``K`` [3, 3] float64 in pixels of the (scaled) image, OpenCV centres (principal point
        ``scale * c_colmap - 0.5``), and ``distortion`` [4] float64 OpenCV ``(k1, k2, p1, p2)``
        (the coefficients the model lacks are zero).

    Raises:
        ValueError: ``model`` is not one of :data:`COLMAP_MODELS`, or ``params`` is too short.
    """
    if model not in COLMAP_CAMERA_PARAMS:
        raise ValueError(f"COLMAP camera model {model} is not one of {', '.join(COLMAP_MODELS)}")
    p = np.asarray(params, np.float64).reshape(-1)
    n = len(COLMAP_CAMERA_PARAMS[model])
    if p.size < n:
        raise ValueError(f"COLMAP camera model {model} has {n} params, got {p.size}")
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        extra = p[3:n]
    else:
        fx, fy, cx, cy = p[:4]
        extra = p[4:n]
    K_colmap = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    K_colmap[:2] *= scale
    distortion = np.zeros(4)
    distortion[: _DISTORTION_OF[model]] = extra
    return opencv_from_colmap_K(K_colmap), distortion


def K_from_colmap_camera(camera: object, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`K_from_colmap_params` of a ``pycolmap.Camera`` (its ``model.name`` and
    ``params``; its ``width`` x ``height`` times ``scale`` is the size ``K`` is for)."""
    return K_from_colmap_params(
        camera.model.name,  # type: ignore[attr-defined]
        np.asarray(camera.params, np.float64),  # type: ignore[attr-defined]
        scale,
    )


def colmap_params_from_K(
    model: str, K: ArrayLike, distortion: ArrayLike | None = None
) -> tuple[float, ...]:
    """A COLMAP camera's ``params`` (COLMAP centres) for intrinsics in the project's conventions.

    Args:
        model: a COLMAP model name of :data:`COLMAP_MODELS`.
        K: [3, 3] intrinsics, OpenCV centres. Its skew ``K[0, 1]`` is ignored (no COLMAP
            model holds one: callers that must refuse it check first). Single-focal models
            take ``f = (fx + fy) / 2`` (callers that must refuse ``fx != fy`` check first).
        distortion: [4] OpenCV ``(k1, k2, p1, p2)``, or None for none.

    Returns:
        the params as Python floats, in COLMAP's order (:data:`COLMAP_CAMERA_PARAMS`), with
        the principal point ``K[:2, 2] + 0.5``.

    Raises:
        ValueError: ``model`` is not one of :data:`COLMAP_MODELS`, or ``distortion`` has a
            non-zero coefficient that ``model`` cannot hold.
    """
    if model not in COLMAP_CAMERA_PARAMS:
        raise ValueError(f"COLMAP camera model {model} is not one of {', '.join(COLMAP_MODELS)}")
    K = np.asarray(K, np.float64)
    dist = np.zeros(4) if distortion is None else np.asarray(distortion, np.float64).reshape(4)
    kept = _DISTORTION_OF[model]
    if np.any(dist[kept:] != 0.0):
        raise ValueError(
            f"COLMAP camera model {model} cannot hold the distortion {dist.tolist()} "
            f"(it has {kept} of k1, k2, p1, p2)"
        )
    fx, fy = float(K[0, 0]), float(K[1, 1])
    cx, cy = (float(v) for v in colmap_from_opencv_pixels(K[:2, 2]))
    extra = tuple(float(v) for v in dist[:kept])
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        return (0.5 * (fx + fy), cx, cy, *extra)
    return (fx, fy, cx, cy, *extra)


@dataclass(frozen=True)
class CameraSet:
    """N cameras with names, poses, intrinsics and image sizes.

    Attributes:
        names: image names, length N, unique.
        cam_from_world: [N, 3, 4] float64 world-to-camera transforms.
        K: [N, 3, 3] float64 intrinsics in pixels of (width, height), OpenCV pixel centres.
        width: [N] int image widths in pixels.
        height: [N] int image heights in pixels.
        distortion: [N, 4] float64 OpenCV (k1, k2, p1, p2); zeros for an ideal pinhole.
    """

    names: tuple[str, ...]
    cam_from_world: np.ndarray
    K: np.ndarray
    width: np.ndarray
    height: np.ndarray
    distortion: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n = len(self.names)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "cam_from_world", np.asarray(self.cam_from_world, np.float64))
        object.__setattr__(self, "K", np.asarray(self.K, np.float64))
        object.__setattr__(self, "width", np.asarray(self.width, np.int64))
        object.__setattr__(self, "height", np.asarray(self.height, np.int64))
        dist = np.zeros((n, 4)) if self.distortion is None else self.distortion
        object.__setattr__(self, "distortion", np.asarray(dist, np.float64))
        if len(set(self.names)) != n:
            raise ValueError("CameraSet: image names must be unique")
        expected = {
            "cam_from_world": (n, 3, 4),
            "K": (n, 3, 3),
            "width": (n,),
            "height": (n,),
            "distortion": (n, 4),
        }
        for key, shape in expected.items():
            if getattr(self, key).shape != shape:
                raise ValueError(
                    f"CameraSet: {key} has shape {getattr(self, key).shape}, expected {shape}"
                )

    def __len__(self) -> int:
        return len(self.names)

    @property
    def R(self) -> np.ndarray:
        """[N, 3, 3] rotations cam_from_world."""
        return self.cam_from_world[:, :, :3]

    @property
    def t(self) -> np.ndarray:
        """[N, 3] translations cam_from_world."""
        return self.cam_from_world[:, :, 3]

    def centers(self) -> np.ndarray:
        """[N, 3] camera centres in world coordinates: C = -R^T t."""
        return -np.einsum("nji,nj->ni", self.R, self.t)

    def world_from_cam(self) -> np.ndarray:
        """[N, 3, 4] camera-to-world transforms [R^T | C]."""
        Rt = np.transpose(self.R, (0, 2, 1))
        return np.concatenate([Rt, self.centers()[:, :, None]], axis=2)

    def index(self) -> dict[str, int]:
        """Map image name -> row."""
        return {name: i for i, name in enumerate(self.names)}

    def select(self, names: list[str] | tuple[str, ...]) -> CameraSet:
        """The cameras of ``names`` (in that order); KeyError naming a missing image."""
        idx = self.index()
        missing = [n for n in names if n not in idx]
        if missing:
            raise KeyError(f"images not in camera set: {missing[:5]}")
        rows = np.array([idx[n] for n in names], dtype=np.int64)
        return CameraSet(
            names=tuple(names),
            cam_from_world=self.cam_from_world[rows],
            K=self.K[rows],
            width=self.width[rows],
            height=self.height[rows],
            distortion=self.distortion[rows],
        )


def distort_simple_radial(xu: np.ndarray, k1: float) -> np.ndarray:
    """Distorted normalised coordinates [M, 2] of undistorted ones ``xu`` [M, 2]:
    ``x_d = x_u (1 + k1 |x_u|^2)`` (COLMAP SIMPLE_RADIAL / OpenCV k1)."""
    xu = np.asarray(xu, np.float64).reshape(-1, 2)
    return xu * (1.0 + k1 * np.sum(xu * xu, axis=1, keepdims=True))


def undistort_simple_radial(xd: np.ndarray, k1: float, iterations: int = 20) -> np.ndarray:
    """Undistorted normalised coordinates [M, 2] of distorted ones ``xd`` [M, 2] under
    ``x_d = x_u (1 + k1 |x_u|^2)`` (the inverse of :func:`distort_simple_radial`), by
    fixed-point iteration on the radius."""
    xd = np.asarray(xd, np.float64).reshape(-1, 2)
    if k1 == 0.0:
        return xd.copy()
    rd = np.linalg.norm(xd, axis=1)
    ru = rd.copy()
    for _ in range(iterations):
        ru = rd / (1.0 + k1 * ru * ru)
    scale = np.where(rd > 0, ru / np.where(rd > 0, rd, 1.0), 1.0)
    return xd * scale[:, None]
