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

Reads: ``embed/features.zarr`` (the local features, extracted once by ``embed``),
``embed/descriptors.zarr``, ``order/order.parquet``, ``order/similarity.zarr``,
``partition/subsets.parquet``, ``infer-subset/subset_KKKK/prediction.zarr``,
``align/cameras.parquet``, ``align/subsets.parquet``.
Writes: ``match/pairs.parquet`` (:class:`MatchPairRow`), ``match/matches.parquet``
(:class:`MatchRow`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.features.store import FeatureStore, features_path
from merg3r_flow.matching.depth_source import DepthSource
from merg3r_flow.matching.matchers import MatcherOptions
from merg3r_flow.pipeline import StageContext, StageResult, StageSpec
from merg3r_flow.results import AlignedImages, read_aligned

#: Verified matches buffered before they are written as one Parquet row group (about 20 MiB).
MATCH_ROW_GROUP = 1_000_000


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


def select_pairs(ctx: StageContext, images: AlignedImages) -> tuple[np.ndarray, np.ndarray]:
    """[P, 2] image-id pairs (a < b) and [P] choosing subset id (-1: pseudo video)."""
    from merg3r_flow.matching.pairs import (
        PairList,
        pseudo_video_pairs,
        subset_knn_pairs,
        union_pairs,
    )
    from merg3r_flow.ordering.similarity import TopKGraph
    from merg3r_flow.schemas.artifacts import (
        DescriptorsGroup,
        OrderRow,
        SimilarityGroup,
        SubsetRow,
    )
    from merg3r_flow.store import open_zarr, read_table

    params: MatchParams = ctx.params
    registered = set(images.image_ids.tolist())
    video = PairList(np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    if params.pairs in ("pseudo_video", "knn+pseudo_video"):
        order = read_table(ctx.inputs["order"] / "order.parquet", OrderRow).to_pylist()
        path = [
            r["image_id"]
            for r in sorted((r for r in order if r["rank"] is not None), key=lambda r: r["rank"])
            if r["image_id"] in registered
        ]
        result = pseudo_video_pairs(np.array(path, np.int64), params.skips)
        video = PairList(np.sort(result.pairs, axis=1), result.subset)
        if params.pairs == "pseudo_video":
            return video.pairs, video.subset

    if params.neighbours == "graph":
        group, _ = open_zarr(ctx.inputs["order"] / "similarity.zarr", SimilarityGroup)
        ids = np.asarray(group["image_ids"][:], np.int64)
        graph = TopKGraph(
            np.asarray(group["neighbors"][:], np.int64),
            np.asarray(group["neighbor_similarity"][:], np.float32),
        )
        source: dict[str, Any] = {"graph": graph}
    else:
        group, _ = open_zarr(ctx.inputs["embed"] / "descriptors.zarr", DescriptorsGroup)
        ids = np.asarray(group["image_ids"][:], np.int64)
        source = {"descriptors": np.asarray(group["descriptors"][:], np.float32)}
    row = {int(i): n for n, i in enumerate(ids)}
    members: dict[int, list[tuple[int, int]]] = {}
    for r in read_table(ctx.inputs["partition"] / "subsets.parquet", SubsetRow).to_pylist():
        if r["image_id"] in registered and r["image_id"] in row:
            members.setdefault(r["subset_id"], []).append((r["position"], row[r["image_id"]]))
    subset_ids = sorted(members)
    subsets = [np.array([m for _p, m in sorted(members[s])], np.int64) for s in subset_ids]
    result = subset_knn_pairs(subsets, k=params.k, **source)
    pairs = np.sort(ids[result.pairs], axis=1) if len(result) else np.zeros((0, 2), np.int64)
    chosen = np.array(subset_ids, np.int64)[result.subset] if len(result) else result.subset
    both = union_pairs(PairList(pairs, chosen), video)
    return both.pairs, both.subset


def lost_images(ctx: StageContext, images: AlignedImages) -> np.ndarray:
    """[A] ids of the images given to a subset that ``align`` left without a camera, ascending
    (those with a global descriptor)."""
    from merg3r_flow.schemas.artifacts import SubsetRow
    from merg3r_flow.store import read_table

    table = read_table(ctx.inputs["partition"] / "subsets.parquet", SubsetRow, columns=["image_id"])
    given = np.unique(table.column("image_id").to_numpy()).astype(np.int64)
    return np.setdiff1d(given, images.image_ids).astype(np.int64)


def select_lost_pairs(ctx: StageContext, images: AlignedImages, lost: np.ndarray) -> np.ndarray:
    """[P, 2] image-id pairs (a < b) of every lost image with similar registered and lost
    images (:func:`merg3r_flow.matching.pairs.lost_image_pairs`)."""
    from merg3r_flow.matching.pairs import lost_image_pairs
    from merg3r_flow.schemas.artifacts import DescriptorsGroup
    from merg3r_flow.store import open_zarr

    params: MatchParams = ctx.params
    group, _ = open_zarr(ctx.inputs["embed"] / "descriptors.zarr", DescriptorsGroup)
    ids = np.asarray(group["image_ids"][:], np.int64)
    row = {int(i): n for n, i in enumerate(ids.tolist())}
    lost_rows = np.array([row[i] for i in lost.tolist() if i in row], np.int64)
    reg_rows = np.array([row[i] for i in images.image_ids.tolist() if i in row], np.int64)
    result = lost_image_pairs(
        lost_rows, reg_rows, np.asarray(group["descriptors"][:], np.float32), params.lost_k
    )
    return np.sort(ids[result.pairs], axis=1) if len(result) else np.zeros((0, 2), np.int64)


def run(ctx: StageContext) -> StageResult:
    from merg3r_flow.errors import InputError
    from merg3r_flow.features.base import resolve_torch_device
    from merg3r_flow.matching import VerifyOptions, make_matcher, verify_with_depth_views
    from merg3r_flow.matching.matchers import Matches
    from merg3r_flow.matching.reuse import subset_matches
    from merg3r_flow.matching.verify import (
        METHOD_BIDIRECTIONAL,
        METHOD_EPIPOLAR,
        METHOD_FUNDAMENTAL,
        METHOD_ONE_WAY,
        verify_fundamental,
    )
    from merg3r_flow.progress import progress_bar
    from merg3r_flow.schemas.matching import MatchPairRow, MatchRow
    from merg3r_flow.store import TableWriter, table_writer, write_table

    params: MatchParams = ctx.params
    feats = FeatureStore(features_path(ctx.inputs["embed"]), params.cache_images)
    features = feats.attrs.extractor
    # sift runs on the CPU in numpy and OpenCV: no torch import for it
    device = "cpu" if features == "sift" else resolve_torch_device(ctx.device or "auto")
    images = read_aligned(ctx.inputs["align"])
    if not len(images.image_ids):
        raise InputError(f"{ctx.inputs['align']}: no registered image; nothing to match")
    lost = lost_images(ctx, images) if params.lost_k > 0 else np.zeros(0, np.int64)
    lost = lost[np.isin(lost, feats.image_ids)]
    pairs, chosen = select_pairs(ctx, images)
    extra = select_lost_pairs(ctx, images, lost) if len(lost) else np.zeros((0, 2), np.int64)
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
    index = images.index()
    pair_cols: dict[str, list[Any]] = {k: [] for k in MatchPairRow.model_fields}
    match_cols: dict[str, list[np.ndarray]] = {k: [] for k in MatchRow.model_fields}
    buffered = 0

    def flush(out: TableWriter) -> None:  # one row group; memory does not grow with N
        nonlocal buffered
        if buffered:
            out.write({k: np.concatenate(v) for k, v in match_cols.items()})
        for v in match_cols.values():
            v.clear()
        buffered = 0

    with (
        table_writer(ctx.out_dir / "matches.parquet", MatchRow) as out,
        progress_bar("match", len(pairs)) as update,
    ):
        for p, ((a, b), s) in enumerate(zip(pairs.tolist(), chosen.tolist(), strict=True)):
            fa, fb = feats.features(a), feats.features(b)
            known = reused.get((a, b))
            m = (
                matcher.match(fa, fb)
                if known is None
                else Matches(known.astype(np.int64), np.ones(len(known), np.float32))
            )
            xa, xb = fa.keypoints[m.indices[:, 0]], fb.keypoints[m.indices[:, 1]]
            if a in index and b in index:
                ia, ib = index[a], index[b]
                v = verify_with_depth_views(
                    xa, xb,
                    images.cam_from_world[ia], images.K[ia],
                    images.cam_from_world[ib], images.K[ib],
                    depth.view(a), depth.view(b), verify,
                )  # fmt: skip
            else:  # an image align left out: no camera to verify with yet
                v = verify_fundamental(
                    xa, xb, params.fundamental_px, params.min_fundamental_inliers
                )
            keep = v.mask
            method = v.method[keep]
            finite = v.error[np.isfinite(v.error)]
            for key, value in (
                ("image_a", a), ("image_b", b), ("subset", None if s < 0 else s),
                ("raw_matches", v.raw), ("verified_matches", v.verified),
                ("bidirectional", int((method == METHOD_BIDIRECTIONAL).sum())),
                ("one_way", int((method == METHOD_ONE_WAY).sum())),
                ("epipolar", int((method == METHOD_EPIPOLAR).sum())),
                ("fundamental", int((method == METHOD_FUNDAMENTAL).sum())),
                ("median_error", float(np.median(finite)) if finite.size else None),
            ):  # fmt: skip
                pair_cols[key].append(value)
            nk = int(keep.sum())
            match_cols["image_a"].append(np.full(nk, a, np.int64))
            match_cols["kp_a"].append(m.indices[keep, 0].astype(np.int32))
            match_cols["image_b"].append(np.full(nk, b, np.int64))
            match_cols["kp_b"].append(m.indices[keep, 1].astype(np.int32))
            match_cols["score"].append(m.scores[keep].astype(np.float32))
            match_cols["error"].append(v.error[keep].astype(np.float32))
            match_cols["method"].append(method.astype(np.int8))
            buffered += nk
            if buffered >= MATCH_ROW_GROUP:
                flush(out)
            update(p + 1, len(pairs))
        flush(out)
    write_table(ctx.out_dir / "pairs.parquet", MatchPairRow, pair_cols)
    raw = int(sum(pair_cols["raw_matches"]))
    verified = int(sum(pair_cols["verified_matches"]))
    return StageResult(
        outputs=["pairs.parquet", "matches.parquet"],
        summary={
            "images": len(images.image_ids) + len(lost), "registered_images": len(images.image_ids),
            "unregistered_images": len(lost), "unregistered_pairs": num_lost_pairs,
            "features": features,
            "pairs": len(pairs), "reused_pairs": len(reused),
            "raw_matches": raw, "verified_matches": verified,
            "verified_fraction": round(verified / raw, 4) if raw else 0.0,
            "epipolar_verified": int(sum(pair_cols["epipolar"])),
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
)
