"""One global camera per image from its estimates in several aligned subsets.

A subset camera ``cam_from_subset = [R_c | t_c]`` moved to the world by
``world_from_subset = (s, R, t)`` (``x_w = s R x_s + t``) becomes
``cam_from_world = [R_c R^T | s t_c - R_c R^T t]``
(:func:`merg3r_flow.geometry.sim3.transform_poses`):
the centre maps by the Sim(3), the orientation rotates by ``R``, and z-depths (camera units)
are multiplied by ``s``, so the projection of every world point is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from merg3r_flow.align.views import camera_centers
from merg3r_flow.geometry.rotations import project_to_rotation, relative_rotation_angle
from merg3r_flow.geometry.sim3 import Sim3, transform_poses


def subset_cameras_to_world(cam_from_subset: np.ndarray, world_from_subset: Sim3) -> np.ndarray:
    """[T, 3, 4] world ``cam_from_world`` of poses [T, 3, 4] given in a subset frame."""
    return transform_poses(cam_from_subset, world_from_subset)


class FusionOptions(BaseModel):
    """How estimates of one image from several subsets are fused."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["best", "average"] = "best"


@dataclass(frozen=True)
class CameraEstimates:
    """M per-(image, subset) camera estimates, already in the world frame.

    Attributes:
        image_ids: [M] int64 image ids (repeated for images in several subsets).
        subset_ids: [M] int64 the subset each estimate comes from.
        cam_from_world: [M, 3, 4] world-frame poses.
        K_original: [M, 3, 3] intrinsics at the original resolution (pixels, OpenCV centres).
        score: [M] >= 0 comparable confidence of the estimate (e.g. :func:`frame_scores`).
        suspect: [M] bool, estimates known to be inconsistent with the other subsets (e.g.
            rejected by every pair check that saw them); ``None``: none is.
    """

    image_ids: np.ndarray
    subset_ids: np.ndarray
    cam_from_world: np.ndarray
    K_original: np.ndarray
    score: np.ndarray
    suspect: np.ndarray | None = None

    def suspect_mask(self) -> np.ndarray:
        """[M] bool ``suspect`` (all False when ``None``)."""
        m = np.asarray(self.image_ids).shape[0]
        return np.zeros(m, bool) if self.suspect is None else np.asarray(self.suspect, bool)

    @staticmethod
    def concatenate(parts: list[CameraEstimates]) -> CameraEstimates:
        """All estimates of ``parts`` in order."""
        if not parts:
            return CameraEstimates(
                np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3, 4)),
                np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0, bool),
            )  # fmt: skip
        return CameraEstimates(
            *(np.concatenate([getattr(p, k) for p in parts]) for k in CameraEstimates._fields()),
            suspect=np.concatenate([p.suspect_mask() for p in parts]),
        )

    @staticmethod
    def _fields() -> tuple[str, ...]:
        return ("image_ids", "subset_ids", "cam_from_world", "K_original", "score")


@dataclass(frozen=True)
class FusedCameras:
    """One camera per requested image.

    Attributes:
        image_ids: [N] the requested ids, in the requested order.
        cam_from_world: [N, 3, 4] world poses; NaN where unregistered.
        K_original: [N, 3, 3] intrinsics at original resolution; NaN where unregistered.
        registered: [N] bool, False for images no (kept) subset registered.
        source_subsets: N tuples of the subsets that estimated each image (ascending).
        chosen_subset: [N] the subset of the highest-scoring estimate (-1 unregistered).
        rotation_spread_deg: [N] largest angle between an estimate and the fused rotation.
        center_spread: [N] largest distance between an estimate's centre and the fused centre
            (world units); 0 for a single estimate, NaN where unregistered.
        suspect: [N] bool, the fused camera rests on suspect estimates only (no subset has a
            consistent estimate of the image).
    """

    image_ids: np.ndarray
    cam_from_world: np.ndarray
    K_original: np.ndarray
    registered: np.ndarray
    source_subsets: list[tuple[int, ...]]
    chosen_subset: np.ndarray
    rotation_spread_deg: np.ndarray
    center_spread: np.ndarray
    suspect: np.ndarray | None = None


def fuse_cameras(
    estimates: CameraEstimates, image_ids: np.ndarray, options: FusionOptions | None = None
) -> FusedCameras:
    """Fuse estimates per image.

    Suspect estimates (``estimates.suspect``) are used only when an image has no other.
    ``best``: the highest-scoring estimate (ties: lowest subset id). ``average``: rotation =
    score-weighted chordal L2 mean, centre = score-weighted mean, intrinsics = score-weighted
    mean (uniform weights when all scores are 0). Images of ``image_ids`` without an estimate
    are unregistered (NaN pose and intrinsics); estimates of images not in ``image_ids`` are
    ignored.
    """
    opts = options or FusionOptions()
    ids = np.asarray(image_ids, np.int64).reshape(-1)
    n = ids.shape[0]
    P = np.full((n, 3, 4), np.nan)
    K = np.full((n, 3, 3), np.nan)
    reg = np.zeros(n, bool)
    chosen = np.full(n, -1, np.int64)
    rot_spread = np.full(n, np.nan)
    c_spread = np.full(n, np.nan)
    sources: list[tuple[int, ...]] = [() for _ in range(n)]
    row = {int(i): k for k, i in enumerate(ids.tolist())}
    groups: dict[int, list[int]] = {}
    for m, img in enumerate(np.asarray(estimates.image_ids, np.int64).tolist()):
        if img in row:
            groups.setdefault(row[img], []).append(m)
    est_P = np.asarray(estimates.cam_from_world, np.float64)
    est_K = np.asarray(estimates.K_original, np.float64)
    est_s = np.asarray(estimates.score, np.float64)
    est_sub = np.asarray(estimates.subset_ids, np.int64)
    est_bad = estimates.suspect_mask()
    bad = np.zeros(n, bool)
    for k, ms in groups.items():
        ms_arr = np.array(sorted(ms, key=lambda m: (-est_s[m], est_sub[m])), np.int64)
        good = ms_arr[~est_bad[ms_arr]]
        bad[k] = good.size == 0
        use = ms_arr if good.size == 0 else good
        best = use[0]
        reg[k] = True
        chosen[k] = est_sub[best]
        sources[k] = tuple(sorted(int(s) for s in est_sub[ms_arr]))
        if opts.mode == "best" or len(use) == 1:
            P[k], K[k] = est_P[best], est_K[best]
        else:
            w = est_s[use]
            w = np.ones(len(use)) if w.sum() <= 0 else w / w.sum()
            Rs = est_P[use, :, :3]
            R = project_to_rotation(np.einsum("m,mij->ij", w, Rs))
            C = w @ camera_centers(est_P[use])
            P[k] = np.concatenate([R, (-R @ C)[:, None]], axis=1)
            K[k] = np.einsum("m,mij->ij", w, est_K[use])
        rot_spread[k] = float(
            np.degrees(np.max(relative_rotation_angle(P[k][None, :, :3], est_P[ms_arr, :, :3])))
        )
        c_spread[k] = float(
            np.max(np.linalg.norm(camera_centers(est_P[ms_arr]) - camera_centers(P[k]), axis=1))
        )
    return FusedCameras(ids, P, K, reg, sources, chosen, rot_spread, c_spread, bad)
