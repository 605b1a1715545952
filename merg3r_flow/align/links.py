"""Links: Sim(3) edges between subsets that share no frame, measured from matched images.

A partition connects subsets only through the frames they share; on a sliding partition that
graph is a chain (0-1-2-...), so an error of one pairwise alignment carries on to every later
subset, and nothing closes the loop where a walk comes back to its start. The places that a
collection revisits are seen by subsets far apart along the chain, so the evidence is in the
images themselves. A link between subsets ``a`` and ``b`` (no registered frame in common) is
found and measured in four steps:

1. Candidates (:func:`link_candidates`): the cosine similarity of ``embed``'s global
   descriptors between the registered images of ``a`` and of ``b``; a subset pair scores its
   best image pair. Every subset proposes its ``partners`` best-scoring subsets, and each
   proposed subset pair its ``image_pairs`` most similar image pairs.
2. Each image pair's local features (``embed``'s) are matched and verified by a RANSAC
   fundamental matrix (no aligned camera is trusted here: they are what the link corrects);
   a pair with fewer than ``min_matches`` inliers is left out.
3. Each verified match whose two keypoints have depth, image ``i`` in subset ``a``'s
   prediction and image ``j`` in ``b``'s (bilinear where the four neighbours have depth, else
   the nearest prediction pixel: a classical backend's depth is its triangulated keypoints),
   is lifted in each subset's own frame: one surface point in
   both frames, a 3D-3D correspondence ``(X_a, X_b)``.
4. ``a_from_b`` by the IRLS Sim(3) of the shared-frame alignment (relative residuals in ``a``'s
   depths). The link is kept when at least ``min_correspondences`` correspondences from at least
   ``min_image_pairs`` image pairs fit it with an inlier fraction of at least
   ``min_inlier_fraction``; its pose-graph weight is ``inlier_fraction`` times the number of
   contributing image pairs, on the scale of a shared-frame edge (the number of kept shared
   frames, 5 on the default partitions).

Cost: the descriptor similarities of every two images in subsets that share no frame (N^2 / 2
dot products at most, as ``order``'s), then at most ``S * partners * image_pairs`` matched
pairs for S subsets (linear in N), each a
matcher call on ``embed``'s features and one RANSAC: on the 1,000-frame walk (11 subsets,
SIFT, 2 CPU cores) 102 image pairs in 55 s; ALIKED + LightGlue forced on a CPU costs 20-60 s a
pair (BENCHMARKS.md, Local features), so ``partners`` and ``image_pairs`` bound it.

Conventions: keypoints in original-image pixels (OpenCV centres); depth is z-depth in subset
units at the prediction resolution, looked up through ``pred_from_orig``; ``a_from_b`` maps
subset b's points to subset a's (``x_a = s R x_b + t``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.align.irls import DegenerateAlignmentError, IrlsOptions, Sim3Fit, irls_sim3
from merg3r_flow.align.views import SubsetView, apply_affine, sample_frame, unproject
from merg3r_flow.geometry.sim3 import Sim3
from merg3r_flow.matching.matchers import MatcherOptions


class LinkOptions(BaseModel):
    """Links between subsets that share no frame (``align.links``; module docstring)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(
        True,
        description="measure Sim(3) edges between subsets that share no frame from matched "
        "similar images, so that the subset graph has cycles (a chain drifts)",
    )
    min_subsets: int = Field(
        5,
        ge=2,
        description="look for links only with at least this many subsets with registered "
        "frames (a short chain hardly drifts, and every link is a chance of a wrong one)",
    )
    partners: int = Field(
        2, ge=1, description="subsets each subset is tried against (its most similar ones)"
    )
    image_pairs: int = Field(
        6, ge=1, description="image pairs matched per subset pair (the most similar ones)"
    )
    min_similarity: float = Field(
        0.0,
        ge=-1.0,
        le=1.0,
        description="skip image pairs whose global descriptors' cosine similarity is below this",
    )
    min_matches: int = Field(
        30, ge=8, description="fewest fundamental-matrix inliers for an image pair to count"
    )
    fundamental_px: float = Field(
        4.0, gt=0.0, description="RANSAC epipolar threshold of the image pairs (pixels)"
    )
    min_correspondences: int = Field(
        30, ge=3, description="fewest lifted 3D-3D correspondences for a link"
    )
    min_image_pairs: int = Field(
        2, ge=1, description="fewest image pairs contributing correspondences for a link"
    )
    min_inlier_fraction: float = Field(
        0.5, gt=0.0, le=1.0, description="fewest of a link's correspondences its Sim(3) fits"
    )
    irls: IrlsOptions = Field(default_factory=IrlsOptions)
    matcher: MatcherOptions = Field(
        default_factory=MatcherOptions,
        description="matcher of the image pairs (its device is align's --device)",
    )


@dataclass(frozen=True)
class LinkCandidate:
    """A pair of subsets to try and the image pairs to match for it.

    Attributes:
        subset_a, subset_b: subset ids, ``a < b``.
        similarity: the best image pair's cosine similarity.
        image_pairs: [P, 2] int64 image ids (one of subset a, one of subset b), best first.
    """

    subset_a: int
    subset_b: int
    similarity: float
    image_pairs: np.ndarray


@dataclass(frozen=True)
class Link:
    """A measured link ``a_from_b`` (or why not).

    Attributes:
        subset_a, subset_b: subset ids.
        a_from_b: the Sim(3), ``None`` when the link was not kept.
        reason: what was measured, or why it was not kept.
        image_pairs_tried: image pairs matched.
        image_pairs_used: image pairs whose verified matches gave correspondences.
        verified_matches: fundamental-matrix inliers over all tried image pairs.
        n_points: lifted 3D-3D correspondences.
        fit: the IRLS fit, when one was made.
        weight: pose-graph weight (0 when not kept).
        scale_a, scale_b: median z-depth of the correspondences in each subset (its units).
    """

    subset_a: int
    subset_b: int
    a_from_b: Sim3 | None
    reason: str
    image_pairs_tried: int
    image_pairs_used: int
    verified_matches: int
    n_points: int
    fit: Sim3Fit | None
    weight: float
    scale_a: float | None
    scale_b: float | None


def link_candidates(
    registered: Mapping[int, np.ndarray],
    descriptors: Mapping[int, np.ndarray],
    connected: set[tuple[int, int]],
    options: LinkOptions,
) -> list[LinkCandidate]:
    """The subset pairs to try, each with its image pairs (module docstring, step 1).

    Args:
        registered: subset id -> [T_s] registered image ids.
        descriptors: image id -> [D] L2-normalised global descriptor (images without one are
            not considered).
        connected: ``(a, b)`` with ``a < b`` of subsets that share a registered frame (never
            candidates).
        options: the link options.

    Returns:
        Candidates sorted by ``(subset_a, subset_b)``.
    """
    subsets = sorted(s for s, ids in registered.items() if len(ids))
    members: dict[int, np.ndarray] = {}
    blocks: dict[int, np.ndarray] = {}
    for s in subsets:
        ids = np.array([i for i in np.asarray(registered[s]).tolist() if i in descriptors])
        if ids.size:
            members[s] = ids.astype(np.int64)
            blocks[s] = np.stack([descriptors[int(i)] for i in ids]).astype(np.float32)
    best: dict[tuple[int, int], float] = {}
    top: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # image pairs, similarity
    for ia, a in enumerate(sorted(members)):
        for b in sorted(members)[ia + 1 :]:
            if (a, b) in connected:
                continue
            sim = blocks[a] @ blocks[b].T
            flat = np.argsort(-sim, axis=None, kind="stable")[: options.image_pairs]
            ra, rb = np.unravel_index(flat, sim.shape)
            top[(a, b)] = (np.stack([members[a][ra], members[b][rb]], axis=1), sim[ra, rb])
            best[(a, b)] = float(sim[ra[0], rb[0]])
    chosen: set[tuple[int, int]] = set()
    for s in members:
        mine = [(v, k) for k, v in best.items() if s in k]
        for _v, key in sorted(mine, key=lambda x: (-x[0], x[1]))[: options.partners]:
            chosen.add(key)
    out = []
    for a, b in sorted(chosen):
        pairs, sim = top[(a, b)]
        keep = sim >= options.min_similarity
        if keep.any():
            out.append(LinkCandidate(a, b, best[(a, b)], pairs[keep].astype(np.int64)))
    return out


def lift_keypoints(view: SubsetView, image_id: int, xy: np.ndarray) -> tuple[np.ndarray, ...]:
    """Points in the subset's frame of an image's keypoints, where its prediction has depth.

    Args:
        view: the subset.
        image_id: one of its registered images.
        xy: [M, 2] keypoints in original-image pixels.

    Returns:
        ``(points [M, 3], depth [M], confidence [M], valid [M] bool)``; rows without depth are
        NaN / 0 and not valid.
    """
    row = view.row(image_id)
    depth, conf = view.frame(row)
    pix = apply_affine(view.pred_from_orig[row], xy)
    z, c, ok = sample_frame(depth, conf, pix, interpolation="bilinear", max_depth_ratio=1.15)
    if not ok.all():  # sparse depth (triangulated keypoints): the nearest pixel
        zn, cn, okn = sample_frame(depth, conf, pix[~ok], interpolation="nearest")
        z[~ok], c[~ok], ok[~ok] = zn, cn, okn
    points = np.full((len(xy), 3), np.nan)
    if ok.any():
        points[ok] = unproject(pix[ok], z[ok], view.K[row], view.cam_from_world[row])
    return points, np.where(ok, z, 0.0), np.where(ok, c, 0.0), ok


MatchFn = Callable[[int, int], tuple[np.ndarray, np.ndarray]]
"""``(image_i, image_j) -> (xy_i [M, 2], xy_j [M, 2])``: verified matched keypoints."""


def measure_link(
    candidate: LinkCandidate,
    view_a: SubsetView,
    view_b: SubsetView,
    matched: MatchFn,
    options: LinkOptions,
) -> Link:
    """``a_from_b`` of one candidate from its image pairs' matches (module docstring, 2-4)."""
    pa, pb, za, zb, ca, cb = [], [], [], [], [], []
    used = verified = 0
    for i, j in candidate.image_pairs.tolist():
        xy_i, xy_j = matched(int(i), int(j))
        verified += len(xy_i)
        if len(xy_i) < options.min_matches:
            continue
        Xa, da, fa, oka = lift_keypoints(view_a, int(i), xy_i)
        Xb, db, fb, okb = lift_keypoints(view_b, int(j), xy_j)
        ok = oka & okb & (da > 0) & (db > 0)
        if not ok.any():
            continue
        used += 1
        pa.append(Xa[ok]), pb.append(Xb[ok]), za.append(da[ok]), zb.append(db[ok])
        ca.append(fa[ok]), cb.append(fb[ok])
    tried = len(candidate.image_pairs)
    n = int(sum(len(p) for p in pa))
    base = dict(
        subset_a=candidate.subset_a, subset_b=candidate.subset_b, image_pairs_tried=tried,
        image_pairs_used=used, verified_matches=verified, n_points=n,
    )  # fmt: skip
    summary = (
        f"cross-subset matches: {used} of {tried} image pairs (best descriptor similarity "
        f"{candidate.similarity:.3f}) gave {n} lifted correspondences"
    )
    if used < options.min_image_pairs or n < options.min_correspondences:
        need = f"{options.min_image_pairs} image pairs and {options.min_correspondences}"
        return Link(
            **base, a_from_b=None, reason=f"{summary}; a link needs {need}", fit=None,
            weight=0.0, scale_a=None, scale_b=None,
        )  # fmt: skip
    points_a, points_b = np.concatenate(pa), np.concatenate(pb)
    depth_a, depth_b = np.concatenate(za), np.concatenate(zb)
    conf_a, conf_b = np.concatenate(ca), np.concatenate(cb)
    weights = np.sqrt(_by_median(conf_a) * _by_median(conf_b))
    scale_a, scale_b = float(np.median(depth_a)), float(np.median(depth_b))
    try:
        fit = irls_sim3(
            points_b, points_a, weights, options.irls, scale=scale_a, point_scale=depth_a
        )
    except DegenerateAlignmentError as exc:
        return Link(
            **base, a_from_b=None, reason=f"{summary}; degenerate: {exc}", fit=None, weight=0.0,
            scale_a=scale_a, scale_b=scale_b,
        )  # fmt: skip
    if fit.inlier_fraction < options.min_inlier_fraction:
        return Link(
            **base, a_from_b=None, fit=fit, weight=0.0, scale_a=scale_a, scale_b=scale_b,
            reason=f"{summary}; their Sim(3) fits {fit.inlier_fraction:.0%} < "
            f"{options.min_inlier_fraction:.0%} (perceptual aliasing or a wrong subset)",
        )  # fmt: skip
    return Link(
        **base, a_from_b=fit.sim3, fit=fit, weight=float(used * fit.inlier_fraction),
        scale_a=scale_a, scale_b=scale_b,
        reason=f"{summary}; Sim(3) fits {fit.inlier_fraction:.0%}",
    )  # fmt: skip


def _by_median(conf: np.ndarray) -> np.ndarray:
    pos = conf[conf > 0]
    med = float(np.median(pos)) if pos.size else 1.0
    return np.clip(conf / (med if med > 0 else 1.0), 0.0, None)


def measure_links(
    candidates: Sequence[LinkCandidate],
    views: Mapping[int, SubsetView],
    matched: MatchFn,
    options: LinkOptions,
    progress: Callable[[int, int], None] | None = None,
) -> list[Link]:
    """:func:`measure_link` for every candidate, in order."""
    out = []
    for k, cand in enumerate(candidates):
        out.append(measure_link(cand, views[cand.subset_a], views[cand.subset_b], matched, options))
        if progress is not None:
            progress(k + 1, len(candidates))
    return out


def find_links(
    views: Mapping[int, SubsetView],
    connected: set[tuple[int, int]],
    embed_dir: Path,
    options: LinkOptions,
    device: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[Link]:
    """Every link of a subset graph (module docstring), from ``embed``'s artifacts.

    Args:
        views: subset id -> its reconstruction.
        connected: subset pairs ``(a, b)``, ``a < b``, that share a registered frame.
        embed_dir: the ``embed`` stage directory (global descriptors, local features).
        options: the link options; nothing is tried with fewer than ``min_subsets`` subsets
            with registered frames, or when not ``enabled``.
        device: torch device of a learned matcher (``None``: auto); SIFT matches on the CPU.
        progress: called with (done, total) after each candidate.
    """
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.features.base import resolve_torch_device
    from merg3r_flow.features.store import FeatureStore, features_path
    from merg3r_flow.matching.matchers import make_matcher
    from merg3r_flow.matching.verify import verify_fundamental
    from merg3r_flow.schemas.artifacts import DescriptorsGroup
    from merg3r_flow.store import open_zarr

    registered = {s: v.registered_image_ids() for s, v in views.items()}
    if not options.enabled or sum(len(r) > 0 for r in registered.values()) < options.min_subsets:
        return []
    group, _ = open_zarr(artifact_path(embed_dir, "embed", "descriptors"), DescriptorsGroup)
    ids = np.asarray(group["image_ids"][:], np.int64)
    desc = np.asarray(group["descriptors"][:], np.float32)
    desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    descriptors = {int(i): desc[k] for k, i in enumerate(ids.tolist())}
    candidates = link_candidates(registered, descriptors, connected, options)
    if not candidates:
        return []
    feats = FeatureStore(features_path(embed_dir), 2 * options.image_pairs)
    extractor = feats.attrs.extractor
    dev = "cpu" if extractor == "sift" else resolve_torch_device(device or "auto")
    matcher = make_matcher(extractor, options.matcher.model_copy(update={"device": dev}))

    def matched(i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        fi, fj = feats.features(i), feats.features(j)
        m = matcher.match(fi, fj)
        xy_i, xy_j = fi.keypoints[m.indices[:, 0]], fj.keypoints[m.indices[:, 1]]
        v = verify_fundamental(xy_i, xy_j, options.fundamental_px, options.min_matches)
        return xy_i[v.mask], xy_j[v.mask]

    return measure_links(candidates, views, matched, options, progress)
