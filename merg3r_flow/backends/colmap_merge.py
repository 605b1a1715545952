"""One subset's split reconstructions joined into one, through the subset's verified matches.

Incremental mapping can split a subset into several models when the views between them are
weakly connected (a later model may register some images of an earlier one too); the backend
used to keep the largest only. A keypoint that model A triangulated, matched (verified, inside
the subset) to a keypoint that model B triangulated, is one surface point seen in two frames,
and so is one keypoint of an image registered in both that both triangulated: each gives a
3D-3D correspondence ``(X_A, X_B)``. A Sim(3) ``a_from_b`` fitted to them by
LO-RANSAC (pycolmap) carries B's cameras and points into A's frame, when enough of them agree:
at least ``min_inliers``, and at least ``min_inlier_ratio`` of the correspondences (a symmetric
object's repeated parts give consistent wrong matches, but few against the right ones).

Models are joined greedily into the largest, the one with most correspondences to the joined
model first, until none passes. The merged poses are those of each model's own mapping, moved
rigidly (no bundle adjustment here: the pipeline's global one follows); an image registered
in both keeps A's pose (and gains B's observations).

Conventions: positions are subset positions (0..T-1); ``obs_keypoint`` indexes the image's
keypoints in the COLMAP database (= embed's feature rows when the features were imported);
``cam_from_world`` [3, 4] world-to-camera; ``a_from_b`` maps B's world points to A's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from types import ModuleType

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.backends.colmap_convert import SparseModel
from merg3r_flow.geometry.sim3 import Sim3, apply_sim3, transform_poses


class MergeOptions(BaseModel):
    """Joining a subset's split models (options of ``colmap`` ``merge``)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(
        True,
        description="join the models a subset's mapping split into, through matched "
        "triangulated keypoints (off: keep the largest model only)",
    )
    min_inliers: int = Field(
        12, ge=4, description="fewest 3D-3D correspondences agreeing with the Sim(3)"
    )
    min_inlier_ratio: float = Field(
        0.5, gt=0.0, le=1.0, description="fewest agreeing correspondences, as a fraction of all"
    )
    max_error: float = Field(
        0.02,
        gt=0.0,
        description="RANSAC inlier distance, as a fraction of the joined model's median "
        "camera-to-point distance",
    )


@dataclass(frozen=True)
class MergeRecord:
    """One model's fate: its registered images, correspondences, inliers, and whether it joined."""

    images: int
    correspondences: int
    inliers: int
    merged: bool


#: (position, keypoint) packed into one int64 key: keypoint indices stay below 2^32
_STRIDE = np.int64(1) << np.int64(32)


def _observed(model: SparseModel) -> tuple[np.ndarray, np.ndarray]:
    """Sorted keys ``position * 2^32 + keypoint`` of the model's observations, and the point
    row of each."""
    keys = model.obs_frame.astype(np.int64) * _STRIDE + model.obs_keypoint.astype(np.int64)
    order = np.argsort(keys, kind="stable")
    return keys[order], model.obs_point[order]


def _point_of(
    observed: tuple[np.ndarray, np.ndarray], frames: np.ndarray, keypoints: np.ndarray
) -> np.ndarray:
    """Point row of each (position, keypoint), -1 where the model has none."""
    keys, rows = observed
    if len(keys) == 0:
        return np.full(len(frames), -1, np.int64)
    want = frames * _STRIDE + keypoints
    pos = np.minimum(np.searchsorted(keys, want), len(keys) - 1)
    return np.where(keys[pos] == want, rows[pos], -1)


def _all_matches(
    matches: Mapping[tuple[int, int], np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every match as (position i, keypoint of i, position j, keypoint of j), each [M]."""
    parts = [(i, j, np.asarray(m, np.int64).reshape(-1, 2)) for (i, j), m in matches.items()]
    if not parts:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, empty
    return (
        np.concatenate([np.full(len(m), i, np.int64) for i, _, m in parts]),
        np.concatenate([m[:, 0] for _, _, m in parts]),
        np.concatenate([np.full(len(m), j, np.int64) for _, j, m in parts]),
        np.concatenate([m[:, 1] for _, _, m in parts]),
    )


def correspondences(
    a: SparseModel,
    b: SparseModel,
    matches: Mapping[tuple[int, int], np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """3D-3D correspondences between models ``a`` and ``b``.

    Args:
        matches: (i, j) subset positions -> [M, 2] verified keypoint indices (of i, of j).

    Returns:
        ``(X_a, X_b)``, each [C, 3]: one row per distinct pair of points (a's, b's) joined by
        at least one match, or by one keypoint of an image that both registered.
    """
    return _correspondences(a, _observed(a), b, _all_matches(matches))


def _correspondences(
    a: SparseModel,
    seen_a: tuple[np.ndarray, np.ndarray],
    b: SparseModel,
    flat: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`correspondences` from ``a``'s :func:`_observed` and the :func:`_all_matches`
    (both computed once by :func:`merge_models` for all the candidates of a round)."""
    fi, ki, fj, kj = flat
    seen_b = _observed(b)
    ra = np.concatenate(
        [
            _point_of(seen_a, fi, ki),
            _point_of(seen_a, fj, kj),
            _point_of(seen_a, b.obs_frame, b.obs_keypoint),
        ]
    )
    rb = np.concatenate([_point_of(seen_b, fj, kj), _point_of(seen_b, fi, ki), b.obs_point])
    keep = (ra >= 0) & (rb >= 0)
    if not keep.any():
        return np.zeros((0, 3)), np.zeros((0, 3))
    rows = np.unique(np.stack([ra[keep], rb[keep]], axis=1), axis=0)
    return a.points[rows[:, 0]], b.points[rows[:, 1]]


def typical_distance(model: SparseModel) -> float:
    """Median distance from an observing camera's centre to the point it observes (the
    model's length unit for thresholds; 0 without observations)."""
    if len(model.obs_point) == 0:
        return 0.0
    P = model.cam_from_world[model.obs_frame]
    X = model.points[model.obs_point]
    x_cam = np.einsum("mij,mj->mi", P[:, :, :3], X) + P[:, :, 3]
    return float(np.median(np.linalg.norm(x_cam, axis=1)))


def fit_a_from_b(
    pycolmap: ModuleType,
    X_a: np.ndarray,
    X_b: np.ndarray,
    max_error: float,
) -> tuple[Sim3 | None, int]:
    """LO-RANSAC Sim(3) with ``X_a ~ a_from_b(X_b)`` (absolute ``max_error``, a's units);
    returns it (None: no estimate) and its inlier count."""
    if len(X_a) < 3:
        return None, 0
    options = pycolmap.RANSACOptions()
    options.max_error = float(max_error)
    options.random_seed = 0
    found = pycolmap.estimate_sim3d_robust(X_b, X_a, options)
    if not found:
        return None, 0
    sim = found["tgt_from_src"]
    R = np.asarray(sim.rotation.matrix(), np.float64)
    return (float(sim.scale), R, np.asarray(sim.translation, np.float64)), int(found["num_inliers"])


def join(a: SparseModel, b: SparseModel, a_from_b: Sim3) -> SparseModel:
    """``a`` with ``b``'s points and the frames only ``b`` registered moved into a's frame by
    ``a_from_b`` (a frame registered in both keeps a's pose; b's observations are kept)."""
    reg = b.registered & ~a.registered
    cam_from_world = a.cam_from_world.copy()
    cam_from_world[reg] = transform_poses(b.cam_from_world[reg], a_from_b)
    K_sfm, k1 = a.K_sfm.copy(), a.k1.copy()
    K_sfm[reg], k1[reg] = b.K_sfm[reg], b.k1[reg]
    na, nb = len(a.points), len(b.points)
    err = (
        (a.mean_reprojection_error * na + b.mean_reprojection_error * nb) / (na + nb)
        if na + nb
        else float("nan")
    )
    return replace(
        a,
        registered=a.registered | reg,
        cam_from_world=cam_from_world,
        K_sfm=K_sfm,
        k1=k1,
        points=np.concatenate([a.points, apply_sim3(a_from_b, b.points)]),
        point_conf=np.concatenate([a.point_conf, b.point_conf]),
        obs_frame=np.concatenate([a.obs_frame, b.obs_frame]),
        obs_point=np.concatenate([a.obs_point, b.obs_point + na]),
        obs_keypoint=np.concatenate([a.obs_keypoint, b.obs_keypoint]),
        mean_reprojection_error=float(err),
    )


def model_rank(model: SparseModel) -> tuple[int, int]:
    """How models compare: registered images, then points (the larger is the better)."""
    return int(model.registered.sum()), len(model.points)


def merge_models(
    pycolmap: ModuleType,
    models: Sequence[SparseModel],
    matches: Mapping[tuple[int, int], np.ndarray],
    options: MergeOptions,
) -> tuple[SparseModel, list[MergeRecord]]:
    """Join ``models`` (one subset's) into the largest.

    Returns:
        the joined model, and per input model (in input order) its :class:`MergeRecord` (the
        largest: merged, with no correspondences counted).
    """
    if not models:
        raise ValueError("merge_models: no model")
    sizes = [int(m.registered.sum()) for m in models]
    first = max(range(len(models)), key=lambda k: model_rank(models[k]))
    joined = models[first]
    records: dict[int, MergeRecord] = {first: MergeRecord(sizes[first], 0, 0, True)}
    left = [k for k in range(len(models)) if k != first]
    flat = _all_matches(matches) if left and options.enabled else None
    while left and flat is not None:
        unit = typical_distance(joined)
        seen = _observed(joined)
        tried: list[tuple[int, int, int, Sim3 | None]] = []
        for k in left:
            X_a, X_b = _correspondences(joined, seen, models[k], flat)
            sim, inliers = (
                fit_a_from_b(pycolmap, X_a, X_b, options.max_error * unit)
                if unit > 0
                else (None, 0)
            )
            tried.append((k, len(X_a), inliers, sim))
        passing = [
            c
            for c in tried
            if c[3] is not None
            and c[2] >= options.min_inliers
            and c[2] >= options.min_inlier_ratio * c[1]
        ]
        for k, n, inliers, _ in tried:
            records[k] = MergeRecord(sizes[k], n, inliers, False)
        if not passing:
            break
        k, n, inliers, sim = max(passing, key=lambda c: (c[2], c[1]))
        assert sim is not None
        joined = join(joined, models[k], sim)
        records[k] = MergeRecord(sizes[k], n, inliers, True)
        left.remove(k)
    for k in left:
        records.setdefault(k, MergeRecord(sizes[k], 0, 0, False))
    return joined, [records[k] for k in range(len(models))]
