"""Stage ``match``: local features, the paper's pair rule, matching and geometric verification.

Local features of every registered image are extracted once, image by image, and appended to
one ragged Zarr group (memory does not grow with N). Pairs (restricted to registered images)
are by default the per-subset k-NN rule (MERG3R Sec. 3.4) plus the pseudo-video pairs (frames
1, 2, 4 and 8 steps apart along the ordering path, the paper's ablation), each pair once:
the path pairs join frames that interleaved subsets keep apart, and give SIFT far longer tracks
(``--pairs knn`` or ``--pairs pseudo_video`` for either rule alone).
Each pair is matched (LightGlue for aliked/disk/superpoint, mutual NN + ratio test for sift) and
verified with the aligned cameras and the depth of each image from its primary subset (scaled
to world units by that subset's Sim(3) scale); depth-less matches fall back to the epipolar
distance. Features and depth maps are read through small LRU caches, so memory is bounded by
``cache_images`` images whatever N.

Images that a subset was given but ``align`` left without a camera (their subset's mapping lost
them, or the subset could not be aligned) get features too, and are paired with their
``lost_k`` most similar registered images and ``lost_k`` most similar lost images (global
descriptors); with no camera to verify by, those pairs are verified by a RANSAC fundamental
matrix (``fundamental_px``), so that ``track`` can register the images against the tracks.
So is a pair of registered images whose cameras reject its matches (``fundamental_fallback``):
a camera its subset misplaced keeps its matches, and ``track`` re-checks it against the tracks.

Reads: ``embed/features.zarr`` (the local features, extracted once by ``embed``),
``embed/descriptors.zarr``, ``order/order.parquet``, ``order/similarity.zarr``,
``partition/subsets.parquet``, ``infer-subset/subset_KKKK/prediction.zarr``,
``align/cameras.parquet``, ``align/subsets.parquet``.
Writes: the artifacts of ``SPEC.outputs`` (pairs, verified matches).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.artifacts import ArtifactSpec
from merg3r_flow.features.store import FeatureStore, features_path
from merg3r_flow.matching.depth_source import DepthSource
from merg3r_flow.matching.matchers import MatcherOptions
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.results import read_aligned
from merg3r_flow.schemas.matching import MatchPairRow, MatchRow

PAIRS = ArtifactSpec(
    "pairs", "pairs.parquet", "table", MatchPairRow,
    help="every pair matched: its rule, raw and verified match counts, how it was verified",
)  # fmt: skip
MATCHES = ArtifactSpec(
    "matches", "matches.parquet", "table", MatchRow,
    help="the verified matches: (image, keypoint) pairs with their score",
)  # fmt: skip


class MatchParams(BaseModel):
    """Parameters of ``merg3r match`` (``matcher`` and ``skips`` are configuration-file only)."""

    model_config = ConfigDict(extra="forbid")

    pairs: Literal["knn+pseudo_video", "knn", "pseudo_video"] = Field(
        "knn+pseudo_video",
        description="'knn': the paper's per-subset k-NN rule; 'pseudo_video': frames along the "
        "ordering path with skip connections (the paper's ablation); 'knn+pseudo_video' "
        "(default): both, each pair once (more accurate than knn alone with SIFT on "
        "interleaved subsets; see BENCHMARKS.md, The defaults on quiet cores)",
    )
    k: int = Field(5, ge=1, description="new partners per frame and subset (knn)")
    global_k: int = Field(
        5,
        ge=0,
        description="with knn: also each frame with its global_k most similar frames of the "
        "whole collection, same neighbours (the pairs between subsets that contiguous subsets "
        "keep apart, e.g. the two ends of an orbit); 0: none",
    )
    neighbours: Literal["exact", "graph"] = Field(
        "exact",
        description="knn neighbours: 'exact' cosine k-NN of the global descriptors within each "
        "subset, or 'graph': the stored top-k similarity graph restricted to the subset",
    )
    skips: list[int] = Field(
        default_factory=lambda: [1, 2, 4, 8], description="path offsets of pseudo_video pairs"
    )
    threshold_px: float = Field(
        8.0, gt=0, description="largest verification error kept, original pixels"
    )
    lost_k: int = Field(
        10,
        ge=0,
        description="pair each image of a subset that align left unregistered with its lost_k "
        "most similar registered images and lost_k most similar unregistered ones (0: none), "
        "so that track can register it against the tracks",
    )
    fundamental_px: float = Field(
        4.0,
        gt=0,
        description="pairs with an unregistered image: RANSAC fundamental-matrix threshold "
        "(epipolar distance, original pixels)",
    )
    min_fundamental_inliers: int = Field(
        15, ge=8, description="pairs with an unregistered image: fewest RANSAC inliers kept"
    )
    fundamental_fallback: bool = Field(
        True,
        description="verify a pair of registered images by a fundamental matrix when their "
        "cameras keep fewer than min_fundamental_inliers of its matches (a misplaced camera's "
        "matches then reach track, which re-checks it)",
    )
    depth_interpolation: Literal["nearest", "bilinear"] = Field(
        "bilinear", description="depth lookup at keypoints"
    )
    epipolar_fallback: bool = Field(
        True, description="verify depth-less matches by the epipolar distance (else reject)"
    )
    reuse_subset_matches: bool = Field(
        True,
        description="take the matches a subset's backend already verified on embed's features "
        "(the colmap backend) instead of matching those pairs again",
    )
    cache_images: int = Field(
        64, ge=2, description="features and depth maps of this many images kept in memory"
    )
    matcher: MatcherOptions = Field(
        default_factory=MatcherOptions,
        description="matcher options (its device is --device)",
    )


def weights_fingerprint(params: MatchParams) -> Mapping[str, str]:
    """Fingerprints of the user-supplied weights files (none for the bundled weights)."""
    from merg3r_flow.hashing import fingerprint_files

    out = {}
    for key, path in (("lightglue_weights", params.matcher.lightglue_weights),):
        if path is not None and Path(path).is_file():
            out[key] = fingerprint_files(Path(path).parent, [Path(path).name])
    return out


def run(ctx: StageContext[MatchParams]) -> StageResult:
    from merg3r_flow.errors import InputError
    from merg3r_flow.features.base import resolve_torch_device
    from merg3r_flow.matching import VerifyOptions, make_matcher
    from merg3r_flow.matching.pairwise import match_and_verify
    from merg3r_flow.matching.reuse import subset_matches
    from merg3r_flow.matching.selection import lost_images, select_lost_pairs, select_pairs
    from merg3r_flow.store import write_table

    params = ctx.params
    feats = FeatureStore(features_path(ctx.inputs["embed"]), params.cache_images)
    features = feats.attrs.extractor
    # sift runs on the CPU in numpy and OpenCV: no torch import for it
    device = "cpu" if features == "sift" else resolve_torch_device(ctx.device or "auto")
    images = read_aligned(ctx.inputs["align"])
    if not len(images.image_ids):
        raise InputError(f"{ctx.inputs['align']}: no registered image; nothing to match")
    lost = (
        lost_images(ctx.inputs["partition"], images) if params.lost_k > 0 else np.zeros(0, np.int64)
    )
    lost = lost[np.isin(lost, feats.image_ids)]
    pairs, chosen = select_pairs(
        images,
        order_dir=ctx.inputs["order"],
        partition_dir=ctx.inputs["partition"],
        embed_dir=ctx.inputs["embed"],
        rule=params.pairs,
        k=params.k,
        skips=params.skips,
        neighbours=params.neighbours,
        global_k=params.global_k,
    )
    extra = (
        select_lost_pairs(ctx.inputs["embed"], images, lost, params.lost_k)
        if len(lost)
        else np.zeros((0, 2), np.int64)
    )
    num_lost_pairs = len(extra)
    pairs = np.concatenate([pairs.reshape(-1, 2), extra]).astype(np.int64)
    chosen = np.concatenate([chosen, np.full(len(extra), -1, np.int64)]).astype(np.int64)

    depth = DepthSource(
        ctx.inputs["infer-subset"], ctx.inputs["align"], images, params.cache_images
    )
    matcher = make_matcher(features, params.matcher.model_copy(update={"device": device}))
    verify = VerifyOptions(
        threshold_px=params.threshold_px,
        interpolation=params.depth_interpolation,
        epipolar_fallback=params.epipolar_fallback,
    )
    reused = (
        subset_matches(ctx.inputs["infer-subset"], pairs) if params.reuse_subset_matches else {}
    )
    pair_cols = match_and_verify(
        pairs,
        chosen,
        feats=feats,
        matcher=matcher,
        reused=reused,
        images=images,
        depth=depth,
        verify=verify,
        fundamental_px=params.fundamental_px,
        min_fundamental_inliers=params.min_fundamental_inliers,
        out_path=MATCHES.at(ctx.out_dir),
        fundamental_fallback=params.fundamental_fallback,
    )
    write_table(PAIRS.at(ctx.out_dir), MatchPairRow, pair_cols)
    raw = int(sum(pair_cols["raw_matches"]))
    verified = int(sum(pair_cols["verified_matches"]))
    return StageResult(
        outputs=[PAIRS.path, MATCHES.path],
        summary={
            "images": len(images.image_ids) + len(lost), "registered_images": len(images.image_ids),
            "unregistered_images": len(lost), "unregistered_pairs": num_lost_pairs,
            "features": features,
            "pairs": len(pairs), "reused_pairs": len(reused),
            "raw_matches": raw, "verified_matches": verified,
            "verified_fraction": round(verified / raw, 4) if raw else 0.0,
            "epipolar_verified": int(sum(pair_cols["epipolar"])),
            "fundamental_verified": int(sum(pair_cols["fundamental"])),
            "pairs_without_verified": int(sum(v == 0 for v in pair_cols["verified_matches"])),
        },
        device=device,
    )  # fmt: skip


SPEC = StageSpec(
    name="match",
    help="Local features, per-subset k-NN pairs, matching and verification with the aligned "
    "cameras and depth.",
    params=MatchParams,
    upstream=("embed", "order", "partition", "infer-subset", "align"),
    run=run,
    external_inputs=weights_fingerprint,
    uses_device=True,
    outputs=(PAIRS, MATCHES),
)
