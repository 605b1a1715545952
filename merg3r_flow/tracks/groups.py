"""Groups of aligned cameras that agree through the tracks, and a second alignment between them.

``align`` places a subset by the frames it shares with its neighbours. When a subset's own
reconstruction is partly wrong (classical SfM on a symmetric object folds a stretch of views
onto the object's other side: a wrong part that is consistent in itself) and the shared frames
lie in the wrong part, the next subset is placed consistently with that wrong part, and so on
down the chain. Each camera of the wrong part then agrees with most of its own tracks, so the
per-camera re-check (:mod:`merg3r_flow.tracks.recheck`) cannot see it; and a whole subset is
not the unit of the error either (the folded subset is half right). The verified matches of
``match`` (within and across subsets) can, at the level of cameras:

1. **Correspondences.** Two observations of one track in two aligned images, both with depth,
   are a 3D-3D correspondence (each lifted with its own image's camera and depth, world
   units); it *agrees* when the two points lie within ``inlier_rel`` of their mean depth.
2. **Groups.** Two images agree when at least ``agree_ratio`` of their (at least
   ``min_pair``) correspondences do; images are merged into groups greedily, the two groups
   whose image pairs agree most in total first, as long as they agree in total
   (:func:`camera_groups`): placements that agree among themselves. A right reconstruction is
   one group (or one large group and small fragments that agree with it in aggregate); a fold
   splits it into two, however many look-alike matches agree with the fold.
3. **A second alignment.** The largest group is the reference. Every other group of at least
   ``min_group_images`` images is aligned to it by a robust Sim(3)
   (:func:`~merg3r_flow.align.irls.irls_sim3`: consensus start, skipped Huber) on the
   correspondences between the two, and moved with its depths when the move is noticeable
   (``min_rotation_deg``, or ``min_shift`` of the depth) and makes at least ``min_gain`` times
   as many of those correspondences agree, at least ``min_agreeing``; a group that already
   agrees with the reference in aggregate joins it unmoved. Groups join one by one, largest
   first, until none can. Which side of a fold is the larger does not matter: both are a
   right reconstruction up to a similarity, and bundle adjustment and the evaluation fix
   the gauge.

Single images are left to the per-camera re-check (it re-estimates the focal length too).
Everything that is not moved keeps align's placement exactly.

Conventions: pixels are original-image pixels with OpenCV centres; ``cam_from_world`` [3, 4]
world-to-camera in align's world frame; a Sim(3) ``(s, R, t)`` maps ``x -> s R x + t``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.store import float_list
from merg3r_flow.tracks.positions import lift_aligned

if TYPE_CHECKING:
    from merg3r_flow.geometry.sim3 import Sim3
    from merg3r_flow.results import AlignedImages
    from merg3r_flow.tracks.unionfind import TrackGraph


class GroupCheckOptions(BaseModel):
    """Options of ``track.groups`` (see :mod:`merg3r_flow.tracks.groups`)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(
        True,
        description="find the groups of aligned cameras that agree through the tracks and "
        "align the groups to the largest (a second alignment after match)",
    )
    inlier_rel: float = Field(
        0.1,
        gt=0.0,
        description="a 3D-3D correspondence agrees within this fraction of its mean depth",
    )
    min_pair: int = Field(
        20, ge=3, description="fewest correspondences for two images to be judged"
    )
    agree_ratio: float = Field(
        0.5,
        gt=0.0,
        le=1.0,
        description="two images (or a group and the reference) agree when this fraction of "
        "their correspondences do",
    )
    min_group_images: int = Field(
        2, ge=1, description="smallest group moved (single images: the per-camera re-check)"
    )
    max_fit_correspondences: int = Field(
        5000, ge=100, description="correspondences a group's Sim(3) is fitted to (sampled above)"
    )
    min_rotation_deg: float = Field(
        5.0, gt=0.0, description="a group turned by less than this is not moved..."
    )
    min_shift: float = Field(
        0.1,
        gt=0.0,
        description="... unless its camera centres move by this fraction of their median depth",
    )
    min_gain: float = Field(
        2.0,
        gt=1.0,
        description="a group is moved when this many times its correspondences with the "
        "reference agree after the move",
    )
    min_agreeing: int = Field(
        100, ge=10, description="fewest correspondences that must agree after a move"
    )
    samples: int = Field(256, ge=16, description="minimal 3-point samples of the robust start")


@dataclass(frozen=True)
class GroupRecheck:
    """The outcome of :func:`recheck_groups`.

    Attributes:
        rows: one row of ``track/groups.parquet`` (:class:`CameraGroupRow`) per group, largest
            first.
        camera_rows: image id -> row of ``track/cameras.parquet`` (:class:`LocalisedCameraRow`)
            of each camera moved with its group.
        images: the cameras after the moves (ids, intrinsics and primary subsets as given).
        z: [O] the observations' world depth, scaled by the move's scale for the observations
            of a moved group's images.
        moved: group id -> the Sim(3) ``(s, R, t)`` applied to it.
    """

    rows: list[dict[str, Any]]
    camera_rows: dict[int, dict[str, Any]]
    images: AlignedImages
    z: np.ndarray
    moved: dict[int, Sim3]


def cross_pairs(
    track: np.ndarray, unit: np.ndarray, usable: np.ndarray, reach: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of observations of one track in different units (e.g. images).

    Observations are ordered by (track, index); each is paired with the next ``reach`` usable
    observations of its track (bounding the cost on long tracks), and pairs within one unit
    are dropped.

    Args:
        track: [O] track id per observation.
        unit: [O] unit per observation.
        usable: [O] bool observations that may be paired.

    Returns:
        ``(first, second)`` [P] observation indices with ``unit[first] < unit[second]``
        (int32 below 2^31 observations).
    """
    index = np.int32 if len(usable) < 2**31 else np.int64  # half the memory of int64
    idx = np.flatnonzero(usable).astype(index)
    idx = idx[np.argsort(np.asarray(track)[idx], kind="stable")]
    t, u = np.asarray(track)[idx], np.asarray(unit)[idx]
    firsts, seconds = [], []
    for k in range(1, reach + 1):
        if k >= idx.size:
            break
        same = (t[:-k] == t[k:]) & (u[:-k] != u[k:])
        i, j = idx[:-k][same], idx[k:][same]
        swap = unit[i] > unit[j]
        firsts.append(np.where(swap, j, i))
        seconds.append(np.where(swap, i, j))
    if not firsts:
        return np.zeros(0, index), np.zeros(0, index)
    return np.concatenate(firsts), np.concatenate(seconds)


def agree_3d(
    A: np.ndarray, B: np.ndarray, za: np.ndarray, zb: np.ndarray, tol: float
) -> np.ndarray:
    """[P] bool: points ``A`` and ``B`` [P, 3] within ``tol`` times their mean depth
    ``(za + zb) / 2`` [P] of each other."""
    return np.linalg.norm(A - B, axis=1) <= tol * 0.5 * (za + zb)


#: camera pairs counted in dense arrays by :func:`camera_groups` (two [n_cams^2] arrays, 0.5 GB
#: at this size: about 5,800 cameras); above, by sorting the correspondences' pair keys
DENSE_PAIR_KEYS = 1 << 25

#: pairs compared at once by :func:`agree_pairs` (its temporaries: about 100 bytes a pair)
AGREE_CHUNK = 1 << 20


def agree_pairs(
    X: np.ndarray, z: np.ndarray, first: np.ndarray, second: np.ndarray, tol: float,
    first_from: Sim3 | None = None,
) -> np.ndarray:  # fmt: skip
    """[P] bool :func:`agree_3d` of ``X[first]`` and ``X[second]`` (points [O, 3], depths
    [O]), ``AGREE_CHUNK`` pairs at a time: the memory is that of the [P] result, not of [P, 3]
    gathered copies (tens of millions of pairs at N = 1,000). ``first_from``: a Sim(3) applied
    to the first points first (their depths times its scale)."""
    from merg3r_flow.geometry.sim3 import apply_sim3

    out = np.zeros(len(first), bool)
    for lo in range(0, len(first), AGREE_CHUNK):
        i, j = first[lo : lo + AGREE_CHUNK], second[lo : lo + AGREE_CHUNK]
        A, za = X[i], z[i]
        if first_from is not None:
            A, za = apply_sim3(first_from, A), first_from[0] * za
        out[lo : lo + AGREE_CHUNK] = agree_3d(A, X[j], za, z[j], tol)
    return out


def _rotation_deg(R: np.ndarray) -> float:
    from merg3r_flow.geometry.rotations import rotation_angle

    return float(np.degrees(rotation_angle(np.asarray(R, np.float64))))


def _sim3_row(sim: Sim3) -> list[float]:
    """``[s, R (9, row-major), t (3)]``."""
    s, R, t = sim
    return [float(s), *np.asarray(R, np.float64).reshape(-1).tolist(), *np.asarray(t).tolist()]


def camera_groups(
    first: np.ndarray, second: np.ndarray, cam: np.ndarray, agree: np.ndarray, n_cams: int,
    options: GroupCheckOptions,
) -> np.ndarray:  # fmt: skip
    """[n_cams] group label per camera, ``0`` the largest group (ties: the lowest camera).

    Greedy agglomerative correlation clustering: every pair of images with at least
    ``min_pair`` correspondences weighs ``agreeing - agree_ratio * correspondences`` (positive
    when they agree); the two groups whose pairs weigh most in total are merged while that
    total is positive. Unlike connected components of the agreeing pairs, a few pairs that
    agree by chance (matches between look-alike parts of a symmetric scene agree with a folded
    placement) cannot join two groups that their other pairs say disagree.

    Args:
        first, second: [P] the correspondences' observations; ``cam`` [O] their camera rows.
        agree: [P] bool the correspondences that agree.
    """
    import heapq

    from merg3r_flow.graphs import UnionFind

    key = cam[first].astype(np.int64) * n_cams + cam[second]
    if n_cams * n_cams <= DENSE_PAIR_KEYS:  # count per camera pair without sorting P keys
        n = np.bincount(key, minlength=n_cams * n_cams)
        ok = np.bincount(key, weights=agree, minlength=n_cams * n_cams)
        uniq = np.flatnonzero(n)
        n, ok = n[uniq], ok[uniq]
    else:
        uniq, inverse = np.unique(key, return_inverse=True)
        n = np.bincount(inverse, minlength=uniq.size)
        ok = np.bincount(inverse, weights=agree, minlength=uniq.size)
    del key
    judged = n >= options.min_pair
    weight = ok[judged] - options.agree_ratio * n[judged]
    adj: list[dict[int, float]] = [{} for _ in range(n_cams)]
    for a, b, w in zip(
        (uniq[judged] // n_cams).tolist(), (uniq[judged] % n_cams).tolist(), weight.tolist(),
        strict=True,
    ):  # fmt: skip
        adj[a][b] = adj[b][a] = w
    heap = [(-w, a, b) for a in range(n_cams) for b, w in adj[a].items() if a < b and w > 0]
    heapq.heapify(heap)
    groups = UnionFind(n_cams)
    while heap:
        neg, a, b = heapq.heappop(heap)
        if groups.find(a) != a or groups.find(b) != b or adj[a].get(b) != -neg:
            continue  # stale: a side was merged, or the total changed (pushed again then)
        if len(adj[a]) < len(adj[b]):
            a, b = b, a
        groups.union(b, a)  # a stays the root, with the merged neighbour totals
        del adj[a][b]
        for c, w in adj[b].items():
            if c == a:
                continue
            del adj[c][b]
            total = adj[a].get(c, 0.0) + w
            adj[a][c] = adj[c][a] = total
            if total > 0:
                heapq.heappush(heap, (-total, min(a, c), max(a, c)))
        adj[b] = {}
    _, labels = np.unique([groups.find(i) for i in range(n_cams)], return_inverse=True)
    size = np.bincount(labels)
    first_cam = np.full(size.size, n_cams)
    np.minimum.at(first_cam, labels, np.arange(n_cams))
    rank = np.lexsort((first_cam, -size))  # largest first, then the lowest camera
    relabel = np.empty_like(rank)
    relabel[rank] = np.arange(rank.size)
    return relabel[labels]


def recheck_groups(
    graph: TrackGraph,
    xy: np.ndarray,
    z: np.ndarray,
    conf: np.ndarray,
    images: AlignedImages,
    options: GroupCheckOptions,
) -> GroupRecheck:
    """Find the groups of cameras that agree and align them to the largest (module docstring).

    Args:
        graph: the tracks; observations sorted by (image, keypoint), one per image per track.
        xy, z, conf: [O, 2] pixel, [O] world z-depth (0: none) and [O] confidence per
            observation.
        images: the aligned cameras (ascending ids).
        options: the thresholds.
    """
    from merg3r_flow.align.irls import DegenerateAlignmentError, IrlsOptions, irls_sim3
    from merg3r_flow.align.views import camera_centers
    from merg3r_flow.geometry.sim3 import apply_sim3, transform_poses

    z = np.asarray(z, np.float64).copy()
    n_obs, n_cams = graph.track.size, len(images.image_ids)
    if not options.enabled or not n_obs or n_cams < 2:
        return GroupRecheck([], {}, images, z, {})
    rows_of, reg, has, X = lift_aligned(graph.image, xy, z, conf, images)
    cams = images.cam_from_world.copy()
    first, second = cross_pairs(graph.track, rows_of, has)
    tol = options.inlier_rel
    agree = agree_pairs(X, z, first, second, tol)
    label = camera_groups(first, second, rows_of, agree, n_cams, options)
    n_groups = int(label.max()) + 1
    size = np.bincount(label, minlength=n_groups)
    joined = np.zeros(n_groups, bool)
    joined[0] = True
    moved: dict[int, Sim3] = {}
    evidence: dict[int, dict[str, Any]] = {}
    rng = np.random.default_rng(0)
    irls = IrlsOptions(init_samples=options.samples, inlier_rel=tol)
    pending = [g for g in range(1, n_groups) if size[g] >= options.min_group_images]
    for g in range(1, n_groups):
        if size[g] < options.min_group_images:
            evidence[g] = {"reason": f"{size[g]} image(s), fewer than min_group_images: left to "
                           "the per-camera re-check"}  # fmt: skip
    progress = True
    while pending and progress:
        progress = False
        for g in list(pending):
            in_g = reg & (label[rows_of] == g)  # observations of the group's images
            in_ref = reg & joined[label[rows_of]]
            sel = np.flatnonzero((in_g[first] & in_ref[second]) | (in_ref[first] & in_g[second]))
            if sel.size < options.min_agreeing:
                evidence[g] = {"correspondences": int(sel.size), "reason": (
                    f"{sel.size} correspondences with the reference group, fewer than "
                    f"min_agreeing ({options.min_agreeing})")}  # fmt: skip
                continue
            flip = in_g[first[sel]]
            src = np.where(flip, first[sel], second[sel])  # the group's observation
            dst = np.where(flip, second[sel], first[sel])  # the reference's
            before = int(agree_pairs(X, z, src, dst, tol).sum())
            ev: dict[str, Any] = {"correspondences": int(sel.size), "agreed": before}
            evidence[g] = ev
            if before >= options.agree_ratio * sel.size:
                joined[g] = progress = True
                pending.remove(g)
                ev["reason"] = "agrees with the reference group as it is"
                continue
            fit_idx = np.arange(sel.size)
            if fit_idx.size > options.max_fit_correspondences:
                fit_idx = np.sort(rng.choice(fit_idx, options.max_fit_correspondences, False))
            try:
                fit = irls_sim3(
                    X[src[fit_idx]], X[dst[fit_idx]], options=irls, point_scale=z[dst[fit_idx]]
                )
            except DegenerateAlignmentError as exc:
                ev["reason"] = f"no Sim(3) to the reference group: {exc}"
                continue
            sim = fit.sim3
            after = int(agree_pairs(X, z, src, dst, tol, first_from=sim).sum())
            ev["agreed_moved"] = after
            rows = np.flatnonzero(label == g)
            depth = float(np.median(z[in_g & has])) if np.any(in_g & has) else 1.0
            shift = float(np.median(np.linalg.norm(
                camera_centers(transform_poses(cams[rows], sim))
                - camera_centers(cams[rows]), axis=1,
            ))) / depth  # fmt: skip
            noticeable = _rotation_deg(sim[1]) >= options.min_rotation_deg or (
                shift >= options.min_shift
            )
            if not noticeable:
                ev["reason"] = (
                    f"the move to the reference group turns it by {_rotation_deg(sim[1]):.1f} "
                    f"deg and shifts it by {shift:.3f} of its depth: under min_rotation_deg and "
                    "min_shift"
                )
                continue
            if after < options.min_agreeing or after < options.min_gain * max(before, 1):
                ev["reason"] = (
                    f"moved, {after} of {sel.size} correspondences agree (as aligned: "
                    f"{before}): fewer than min_gain x {before} or min_agreeing"
                )
                continue
            cams[rows] = transform_poses(cams[rows], sim)
            z[in_g] *= float(sim[0])
            X[in_g & has] = apply_sim3(sim, X[in_g & has])
            moved[g] = sim
            joined[g] = progress = True
            pending.remove(g)
            ev["reason"] = None
    camera_rows: dict[int, dict[str, Any]] = {}
    for g in moved:
        for k in np.flatnonzero(label == g).tolist():
            camera_rows[int(images.image_ids[k])] = {
                "image_id": int(images.image_ids[k]), "aligned": True, "agreed": None,
                "registered": True, "cam_from_world": float_list(cams[k]),
                "K": float_list(images.K[k]),
                "width": int(images.width[k]), "height": int(images.height[k]),
                "correspondences": 0, "inliers": 0, "round": None, "reason": None,
                "corrected_group": int(g),
            }  # fmt: skip
    rows_out = []
    for g in range(n_groups):
        ev = evidence.get(g, {})
        sim = moved.get(g)
        members = np.flatnonzero(label == g)
        rows_out.append({
            "group_id": g,
            "images": int(size[g]),
            "subsets": sorted({int(s) for s in images.primary_subset[members].tolist()}),
            "reference": g == 0,
            "joined": bool(joined[g]),
            "moved": sim is not None,
            "correspondences": ev.get("correspondences"),
            "agreed": ev.get("agreed"),
            "agreed_moved": ev.get("agreed_moved"),
            "scale": float(sim[0]) if sim is not None else None,
            "rotation_deg": _rotation_deg(sim[1]) if sim is not None else None,
            "world_from_world": _sim3_row(sim) if sim is not None else None,
            "reason": None if g == 0 else ev.get("reason"),
        })  # fmt: skip
    return GroupRecheck(rows_out, camera_rows, replace(images, cam_from_world=cams), z, moved)


__all__ = ["GroupCheckOptions", "GroupRecheck", "agree_3d", "agree_pairs", "camera_groups",
           "cross_pairs", "recheck_groups"]  # fmt: skip
