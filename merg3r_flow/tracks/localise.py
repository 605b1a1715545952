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
here, for pycolmap, and undone, by :mod:`merg3r_flow.geometry.cameras`); ``cam_from_world``
[3, 4] world-to-camera; ``K`` [3, 3].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.geometry.cameras import (
    K_from_colmap_camera,
    colmap_from_opencv_pixels,
    colmap_params_from_K,
)
from merg3r_flow.store import float_list
from merg3r_flow.tracks.positions import ObservedCameras, locate_tracks
from merg3r_flow.tracks.triangulate import TriangulationOptions

if TYPE_CHECKING:
    from merg3r_flow.results import AlignedImages
    from merg3r_flow.tracks.unionfind import TrackGraph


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
    recheck: bool = Field(
        True,
        description="re-check each aligned camera against the other images' tracks: "
        "re-localise it, or drop it, when its pose disagrees with them",
    )
    recheck_ratio: float = Field(
        0.9,
        gt=0.0,
        le=1.0,
        description="an aligned camera is re-localised when fewer than this fraction of its "
        "correspondences agree with its pose",
    )
    min_gain: float = Field(
        1.2,
        ge=1.0,
        description="a re-localised pose replaces the aligned one when it has this many times "
        "the agreeing correspondences",
    )
    recheck_min_ratio: float = Field(
        0.3,
        gt=0.0,
        le=1.0,
        description="fewest inliers, as a fraction of the correspondences, of a pose that "
        "replaces an aligned camera's (it competes with the aligned pose, so it may be lower "
        "than min_inlier_ratio)",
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
    min_ratio: float | None = None,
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
        min_ratio: fewest inliers as a fraction of the correspondences, instead of
            ``options.min_inlier_ratio`` (a re-check of an aligned camera passes
            ``options.recheck_min_ratio``).
    """
    import pycolmap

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
        K_start = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    else:
        K_start = np.asarray(K_guess, np.float64)
    camera = pycolmap.Camera(  # f = (fx + fy) / 2 of K_start
        model="SIMPLE_PINHOLE", width=int(width), height=int(height),
        params=list(colmap_params_from_K("SIMPLE_PINHOLE", K_start)),
    )  # fmt: skip
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = K_guess is None
    estimation.ransac.max_error = float(options.max_error_px)
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = True
    result = pycolmap.estimate_and_refine_absolute_pose(
        colmap_from_opencv_pixels(xy), xyz, camera, estimation, refinement
    )
    if result is None:
        return _failed(n, f"no absolute pose from {n} 2D-3D correspondences (RANSAC failed)")
    inliers = np.asarray(result["inlier_mask"], bool).reshape(-1)
    k = int(inliers.sum())
    ratio, ratio_name = (
        (options.min_inlier_ratio, "min_inlier_ratio") if min_ratio is None
        else (min_ratio, "recheck_min_ratio")
    )  # fmt: skip
    if k < options.min_inliers or k < ratio * n:
        return _failed(
            n, f"{k} of {n} 2D-3D correspondences agree on a pose, fewer than "
            f"max({options.min_inliers}, {ratio:g} x {n}) "
            f"(track.localise.min_inliers / {ratio_name})",
        )  # fmt: skip
    f = float(np.asarray(camera.params, np.float64)[0])
    if not (np.isfinite(f) and f > 0):
        return _failed(n, f"the absolute pose came with an invalid focal length ({f})")
    K, _distortion = K_from_colmap_camera(camera)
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


def localise_lost_images(
    graph: TrackGraph,
    xy: np.ndarray,
    z: np.ndarray,
    conf: np.ndarray,
    images: AlignedImages,
    lost: dict[int, tuple[int, int]],
    options: LocaliseOptions,
    triangulation: TriangulationOptions,
    excluded: np.ndarray | None = None,
) -> tuple[dict[int, dict[str, Any]], ObservedCameras, np.ndarray]:
    """Register the images of ``lost`` (image id -> (width, height)) against the tracks.

    Up to ``options.rounds`` passes: each locates the tracks from the observations of the
    images with a camera so far (:func:`~merg3r_flow.tracks.positions.locate_tracks`), then
    tries :func:`localise_image` on every image still pending; a pass that registers nothing
    ends the loop.

    Args:
        graph: the tracks; observations sorted by (image, keypoint).
        xy, z, conf: [O, 2] pixel, [O] world depth and [O] confidence per observation.
        images: the registered images (ascending ids).
        lost: the images ``align`` left out, with their sizes.
        options: acceptance of a pose (``enabled``, ``rounds``, inlier thresholds).
        triangulation: DLT acceptance for tracks without depth.
        excluded: optional [O] bool observations of registered images that stay out of the
            tracks (a re-localised image's outliers, :mod:`merg3r_flow.tracks.recheck`).

    Returns:
        (rows of ``track/cameras.parquet`` by image id, the camera of every observation
        (the aligned cameras, then those registered here; row -1 for the observations of
        images without a camera), active [O] bool:
        the observations that stay in the tracks: those of registered images, and the inlier
        observations of the images registered here).
    """
    n_obs = graph.track.size
    # images.image_ids is ascending: each observation's camera row by binary search
    n_cams = len(images.image_ids)
    rows_of = np.clip(np.searchsorted(images.image_ids, graph.image), 0, max(n_cams - 1, 0))
    reg = (images.image_ids[rows_of] == graph.image) if n_cams else np.zeros(n_obs, bool)
    cam_row = np.where(reg, rows_of, -1).astype(np.int64)
    table_P = [np.asarray(images.cam_from_world, np.float64).reshape(-1, 3, 4)]
    table_K = [np.asarray(images.K, np.float64).reshape(-1, 3, 3)]

    def cameras() -> ObservedCameras:
        return ObservedCameras(cam_row, np.concatenate(table_P), np.concatenate(table_K))

    active = reg & ~excluded if excluded is not None else reg.copy()
    sizes = np.stack([images.width, images.height], axis=1)
    obs_of: dict[int, np.ndarray] = {}
    if n_obs:  # observations are sorted by (image, keypoint): one block per image
        for image_id in lost:
            lo = int(np.searchsorted(graph.image, image_id, side="left"))
            hi = int(np.searchsorted(graph.image, image_id, side="right"))
            obs_of[image_id] = np.arange(lo, hi, dtype=np.int64)
    out: dict[int, dict[str, Any]] = {}
    for image_id, (w, h) in lost.items():
        out[image_id] = {
            "image_id": image_id, "aligned": False, "agreed": None, "registered": False,
            "cam_from_world": None, "K": None, "width": int(w), "height": int(h),
            "correspondences": 0, "inliers": 0, "round": None, "corrected_group": None,
            "reason": "no verified match with a registered image"
            if len(obs_of.get(image_id, ())) == 0 else None,
        }  # fmt: skip
    pending = [i for i in lost if len(obs_of.get(i, ()))]
    if not options.enabled:
        for i in pending:
            out[i]["reason"] = "not tried (track.localise.enabled is false)"
        return out, cameras(), active
    for round_ in range(1, options.rounds + 1):
        if not pending:
            break
        points = locate_tracks(
            graph.track[active], graph.num_tracks, xy[active], cameras().take(active),
            z[active], conf[active], None, triangulation,
        )  # fmt: skip
        done = []
        for image_id in pending:
            o = obs_of[image_id]
            o = o[points.valid[graph.track[o]]]
            w, h = lost[image_id]
            guess = intrinsics_guess(w, h, sizes, images.K)
            result = localise_image(xy[o], points.xyz[graph.track[o]], w, h, guess, options)
            row = out[image_id]
            row["correspondences"] = result.correspondences
            if not result.ok:
                row["reason"] = result.reason
                continue
            keep = o[result.inliers]
            cam_row[obs_of[image_id]] = sum(len(P) for P in table_P)
            table_P.append(np.asarray(result.cam_from_world, np.float64).reshape(1, 3, 4))
            table_K.append(np.asarray(result.K, np.float64).reshape(1, 3, 3))
            active[keep] = True
            row.update(
                registered=True, cam_from_world=float_list(result.cam_from_world),
                K=float_list(result.K),
                inliers=int(result.inliers.sum()), round=round_, reason=None,
            )  # fmt: skip
            done.append(image_id)
        if not done:
            break
        pending = [i for i in pending if i not in done]
    return out, cameras(), active
