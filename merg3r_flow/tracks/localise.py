"""Register images that no subset placed, against the global tracks (absolute pose, RANSAC).

An image that ``align`` left unregistered (its subset's mapping lost it, or its whole subset
could not be aligned) but that ``match`` paired with registered images has observations in
tracks whose 3D points come from the registered images. Those 2D-3D correspondences give its
pose by pycolmap's LO-RANSAC absolute pose (P3P, or P4Pf when its focal length is unknown),
refined on the inliers. An image is accepted with at least ``min_inliers`` inliers making up at
least ``min_inlier_ratio`` of its correspondences; its outlier observations leave their tracks.
(A low ratio lets views of a symmetric object register on the model's other side, rotated by
about 180 degrees; see BENCHMARKS.md, Divide and conquer, for the lego run behind the default.)

Conventions: pixels are original-image pixels with OpenCV centres (COLMAP's +0.5 is applied
here, for pycolmap, and undone by :func:`colmap_camera_intrinsics`); ``cam_from_world`` [3, 4]
world-to-camera; ``K`` [3, 3].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class LocaliseOptions(BaseModel):
    """Acceptance of an absolute pose (options of ``track.localise``)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(
        True, description="register the images that align left out against the tracks"
    )
    min_inliers: int = Field(24, ge=6, description="fewest RANSAC inliers for a pose")
    min_inlier_ratio: float = Field(
        0.5,
        gt=0.0,
        le=1.0,
        description="fewest inliers as a fraction of correspondences (a low ratio admits poses "
        "flipped onto a symmetric part of the scene)",
    )
    max_error_px: float = Field(
        8.0, gt=0.0, description="RANSAC inlier threshold (reprojection error, original px)"
    )
    rounds: int = Field(
        3,
        ge=1,
        description="passes: images registered in one pass add tracks for the next",
    )


@dataclass(frozen=True)
class Localisation:
    """The outcome for one image.

    Attributes:
        ok: a pose was accepted.
        cam_from_world: [3, 4] world-to-camera (NaN when not ``ok``).
        K: [3, 3] intrinsics, original pixels, OpenCV centres (NaN when not ``ok``).
        correspondences: 2D-3D correspondences tried.
        inliers: [C] bool inlier flag per correspondence (all False when not ``ok``).
        reason: why it failed ("" when ``ok``), a sentence a user can act on.
    """

    ok: bool
    cam_from_world: np.ndarray
    K: np.ndarray
    correspondences: int
    inliers: np.ndarray
    reason: str = ""


def _failed(n: int, reason: str) -> Localisation:
    return Localisation(
        False, np.full((3, 4), np.nan), np.full((3, 3), np.nan), n, np.zeros(n, bool), reason
    )


def localise_image(
    xy: np.ndarray,
    xyz: np.ndarray,
    width: int,
    height: int,
    K_guess: np.ndarray | None,
    options: LocaliseOptions,
) -> Localisation:
    """The pose of one image from its 2D-3D correspondences.

    Args:
        xy: [C, 2] observed pixels (original resolution, OpenCV centres).
        xyz: [C, 3] world points of those observations' tracks.
        width, height: the image size (pixels).
        K_guess: [3, 3] intrinsics to start from (e.g. those of registered images of the same
            size), or None: the focal length is then estimated (P4Pf) with the principal point
            at the image centre.
        options: acceptance thresholds.
    """
    import pycolmap

    from merg3r_flow.backends.colmap_convert import colmap_camera_intrinsics

    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    n = len(xy)
    if n < options.min_inliers:
        return _failed(
            n, f"{n} 2D-3D correspondences with the registered images, fewer than the "
            f"{options.min_inliers} needed (track.localise.min_inliers)",
        )  # fmt: skip
    if K_guess is None:
        f, cx, cy = 1.2 * max(width, height), (width - 1) / 2.0, (height - 1) / 2.0
    else:
        K_guess = np.asarray(K_guess, np.float64)
        f, cx, cy = 0.5 * (K_guess[0, 0] + K_guess[1, 1]), K_guess[0, 2], K_guess[1, 2]
    camera = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=int(width), height=int(height),
        params=[float(f), float(cx) + 0.5, float(cy) + 0.5],
    )  # fmt: skip
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = K_guess is None
    estimation.ransac.max_error = float(options.max_error_px)
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = True
    result = pycolmap.estimate_and_refine_absolute_pose(
        xy + 0.5, xyz, camera, estimation, refinement
    )
    if result is None:
        return _failed(n, f"no absolute pose from {n} 2D-3D correspondences (RANSAC failed)")
    inliers = np.asarray(result["inlier_mask"], bool).reshape(-1)
    k = int(inliers.sum())
    if k < options.min_inliers or k < options.min_inlier_ratio * n:
        return _failed(
            n, f"{k} of {n} 2D-3D correspondences agree on a pose, fewer than "
            f"max({options.min_inliers}, {options.min_inlier_ratio:g} x {n}) "
            "(track.localise.min_inliers / min_inlier_ratio)",
        )  # fmt: skip
    f = float(np.asarray(camera.params, np.float64)[0])
    if not (np.isfinite(f) and f > 0):
        return _failed(n, f"the absolute pose came with an invalid focal length ({f})")
    K, _k1 = colmap_camera_intrinsics("SIMPLE_PINHOLE", np.asarray(camera.params, np.float64))
    cam_from_world = np.asarray(result["cam_from_world"].matrix(), np.float64)
    return Localisation(True, cam_from_world, K, n, inliers)


def intrinsics_guess(
    width: int, height: int, sizes: np.ndarray, K: np.ndarray
) -> np.ndarray | None:
    """[3, 3] the median intrinsics of registered images of the same size (``sizes`` [N, 2]
    (width, height), ``K`` [N, 3, 3]), or None when no registered image has that size."""
    same = (np.asarray(sizes)[:, 0] == width) & (np.asarray(sizes)[:, 1] == height)
    if not same.any():
        return None
    return np.median(np.asarray(K, np.float64)[same], axis=0)
