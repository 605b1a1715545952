"""Re-check the aligned cameras against the tracks of the other images (leave one out).

A subset's reconstruction can place one image wrongly while it places the others well: classical
SfM on a symmetric object flips a view onto the object's other side, or seats it tens of degrees
off. Such a pose disagrees with the points that the *other* images' depth gives its tracks. For
each aligned image, the points of its tracks are located from the other images' observations
with depth (the per-coordinate median of their lifted points, this image's own left out: a
median, unlike the confidence-weighted mean of MERG3R Sec. 3.4, is not dragged by another
misplaced camera of the same track) and its observations of them are projected with its aligned
camera; an observation *agrees* when it reprojects within ``max_error_px`` in front of the
camera. Then:

- at least ``recheck_ratio`` of the correspondences agree: the camera is kept as aligned;
- else an absolute pose is estimated from the same 2D-3D correspondences
  (:func:`~merg3r_flow.tracks.localise.localise_image`, from the aligned intrinsics and with the
  focal length estimated afresh, P4Pf, whichever has more inliers); when it is
  accepted (at least ``min_inliers`` inliers making up ``recheck_min_ratio`` of the
  correspondences: it competes with the aligned pose, so the floor is lower than for an image
  align left out) and has at least ``min_gain`` times as many inliers as the aligned pose has
  agreeing correspondences, it replaces the aligned pose (*re-localised*);
- else the camera is kept when at least ``recheck_min_ratio`` of its correspondences agree with
  its pose (no pose explains them clearly better: on a symmetric or repetitive scene, a good
  camera's correspondences include many wrong matches), and *dropped*, with the reason, when
  fewer do (no pose explains its correspondences);
- an image with fewer than ``min_inliers`` correspondences is kept: too little evidence to
  overrule its subset.

The subset that misplaced a re-localised or dropped image also made its depth, so that depth no
longer lifts its observations: a re-localised image keeps only its inlier observations in the
tracks (located by the others, or triangulated), a dropped one none.

Conventions: pixels are original-image pixels with OpenCV centres; ``cam_from_world`` [3, 4]
world-to-camera in align's world frame; ``K`` [3, 3].
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from merg3r_flow.store import float_list
from merg3r_flow.tracks.localise import localise_image
from merg3r_flow.tracks.positions import lift_aligned

if TYPE_CHECKING:
    from merg3r_flow.results import AlignedImages
    from merg3r_flow.tracks.localise import LocaliseOptions
    from merg3r_flow.tracks.unionfind import TrackGraph


@dataclass(frozen=True)
class Recheck:
    """The outcome of :func:`recheck_aligned`.

    Attributes:
        rows: image id -> row of ``track/cameras.parquet`` (:class:`LocalisedCameraRow`, with
            ``aligned`` True) of each re-localised or dropped image.
        images: the cameras after the re-check: dropped images removed, re-localised ones with
            their new pose and intrinsics and ``primary_subset`` -1 (no subset depth).
        z: [O] the observations' depth, 0 for the observations of re-localised and dropped
            images.
        excluded: [O] bool observations that leave the tracks (a re-localised image's
            observations other than its inliers).
        checked: aligned images with enough correspondences to be judged.
    """

    rows: dict[int, dict[str, Any]]
    images: AlignedImages
    z: np.ndarray
    excluded: np.ndarray
    checked: int


def agreeing(
    cam_from_world: np.ndarray, K: np.ndarray, xy: np.ndarray, xyz: np.ndarray, max_error_px: float
) -> np.ndarray:
    """[C] bool: the correspondences ``xy`` [C, 2] (pixels) <-> ``xyz`` [C, 3] (world) that the
    camera (``cam_from_world`` [3, 4], ``K`` [3, 3]) sees in front of it within ``max_error_px``
    pixels of reprojection error."""
    x_cam = np.asarray(xyz, np.float64) @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    front = x_cam[:, 2] > 0
    uv = x_cam @ np.asarray(K, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(uv[:, :2] / uv[:, 2:3] - xy, axis=1)
    return front & (err < max_error_px)


def leave_one_out_median(track: np.ndarray, num_tracks: int, X: np.ndarray, has: np.ndarray):
    """Per observation, the per-coordinate median of its track's points *without* its own.

    Args:
        track: [O] track id per observation (0..L-1).
        num_tracks: L.
        X: [O, 3] a point per observation (read only where ``has``).
        has: [O] bool the observations that have a point.

    Returns:
        ([O, 3] float64 the median of the other observations' points of the same track, [O]
        int64 how many points that median is over; rows with 0 are NaN).
    """
    track = np.asarray(track, np.int64)
    n_obs = track.size
    idx = np.flatnonzero(has)
    t = track[idx]
    count = np.bincount(t, minlength=num_tracks)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    own = has.astype(np.int64)
    m = count[track] - own  # points left once the observation's own is out
    out = np.full((n_obs, 3), np.nan)
    valid = m > 0
    if not idx.size:
        return out, np.zeros(n_obs, np.int64)
    s_t = start[track]
    middle = ((m - 1) // 2, m // 2)  # the remaining points' middle one(s), 0-based
    for d in range(3):
        order = idx[np.lexsort((X[idx, d], t))]
        values = X[order, d]
        rank = np.full(n_obs, -1, np.int64)  # own position among the track's sorted points
        rank[order] = np.arange(order.size) - start[track[order]]
        picked = []
        for j in middle:  # the j-th remaining point: skip the observation's own
            jj = j + ((rank >= 0) & (j >= rank))
            picked.append(values[np.clip(s_t + jj, 0, values.size - 1)])
        out[valid, d] = (0.5 * (picked[0] + picked[1]))[valid]
    return out, np.where(valid, m, 0)


def recheck_aligned(
    graph: TrackGraph,
    xy: np.ndarray,
    z: np.ndarray,
    conf: np.ndarray,
    images: AlignedImages,
    options: LocaliseOptions,
) -> Recheck:
    """Re-check every aligned camera against the other images' tracks (module docstring).

    Args:
        graph: the tracks; observations sorted by (image, keypoint), one per image per track.
        xy, z, conf: [O, 2] pixel, [O] world z-depth (0: none) and [O] confidence per
            observation.
        images: the aligned cameras (ascending ids).
        options: ``recheck``, ``recheck_ratio``, ``min_gain`` and the acceptance thresholds.
    """
    n_obs = graph.track.size
    z = np.asarray(z, np.float64).copy()
    excluded = np.zeros(n_obs, bool)
    n_cams = len(images.image_ids)
    if not options.recheck or not n_obs or not n_cams:
        return Recheck({}, images, z, excluded, 0)
    _rows_of, _reg, has, X = lift_aligned(graph.image, xy, z, conf, images)
    points, support = leave_one_out_median(graph.track, graph.num_tracks, X, has)

    cams, Ks = images.cam_from_world.copy(), images.K.copy()
    primary = images.primary_subset.copy()
    dropped = np.zeros(n_cams, bool)
    rows: dict[int, dict[str, Any]] = {}
    checked = 0
    for k, image_id in enumerate(images.image_ids.tolist()):
        lo = int(np.searchsorted(graph.image, image_id, side="left"))
        hi = int(np.searchsorted(graph.image, image_id, side="right"))
        o = np.arange(lo, hi)
        o = o[support[o] > 0]  # another image's depth locates the track
        if len(o) < options.min_inliers:
            continue
        checked += 1
        P = points[o]
        n = len(o)
        agree = int(agreeing(cams[k], Ks[k], xy[o], P, options.max_error_px).sum())
        if agree >= options.recheck_ratio * n:
            continue
        w_img, h_img = int(images.width[k]), int(images.height[k])
        # the subset that misplaced the camera also estimated its intrinsics: the focal length
        # is estimated afresh too (P4Pf), and the pose with more inliers is kept
        result = max(
            (
                localise_image(xy[o], P, w_img, h_img, guess, options, options.recheck_min_ratio)
                for guess in (Ks[k], None)
            ),
            key=lambda r: int(r.inliers.sum()),
        )
        found = int(result.inliers.sum())
        row: dict[str, Any] = {
            "image_id": int(image_id), "aligned": True, "agreed": agree, "width": w_img,
            "height": h_img, "correspondences": n, "round": None, "corrected_group": None,
        }  # fmt: skip
        if result.ok and found >= options.min_gain * agree and found > agree:
            cams[k], Ks[k], primary[k] = result.cam_from_world, result.K, -1
            block = np.arange(lo, hi)
            excluded[block] = True
            excluded[o[result.inliers]] = False
            z[block] = 0.0
            row.update(
                registered=True, cam_from_world=float_list(result.cam_from_world),
                K=float_list(result.K),
                inliers=found, reason=None,
            )  # fmt: skip
        elif agree < options.recheck_min_ratio * n:
            dropped[k] = True
            z[lo:hi] = 0.0
            why = result.reason if not result.ok else (
                f"the pose found has {found} inliers, not {options.min_gain:g} x {agree}"
            )  # fmt: skip
            row.update(
                registered=False, cam_from_world=None, K=None, inliers=0,
                reason=f"its aligned pose (subset {int(images.primary_subset[k])}) agrees with "
                f"{agree} of {n} correspondences with the other images' tracks, fewer than "
                f"{options.recheck_min_ratio:g} x {n} (track.localise.recheck_min_ratio), and "
                f"re-localising it failed: {why}",
            )  # fmt: skip
        else:
            continue
        rows[int(image_id)] = row
    keep = ~dropped
    checked_images = replace(
        images,
        image_ids=images.image_ids[keep], cam_from_world=cams[keep], K=Ks[keep],
        width=images.width[keep], height=images.height[keep], primary_subset=primary[keep],
    )  # fmt: skip
    return Recheck(rows, checked_images, z, excluded, checked)


__all__ = ["Recheck", "agreeing", "leave_one_out_median", "recheck_aligned"]
