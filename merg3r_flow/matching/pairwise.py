"""Match and verify a list of image pairs, streaming the verified matches to Parquet.

For each pair, the matches a subset's backend already verified are reused when given
(:mod:`merg3r_flow.matching.reuse`), else the local features are matched; the matches are then
verified with the aligned cameras and the depth of both images
(:func:`~merg3r_flow.matching.verify.verify_with_depth_views`), or, for a pair with an image
that ``align`` left without a camera (and, with ``fundamental_fallback``, a pair whose cameras
reject its matches), by a RANSAC fundamental matrix
(:func:`~merg3r_flow.matching.verify.verify_fundamental`). Features and depth maps come through
LRU caches and verified matches leave in row groups of :data:`MATCH_ROW_GROUP`, so memory does
not grow with the number of pairs.

Writes: ``matches.parquet`` (:class:`~merg3r_flow.schemas.matching.MatchRow`); returns the
columns of ``pairs.parquet`` (:class:`~merg3r_flow.schemas.matching.MatchPairRow`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.features.store import FeatureStore
from merg3r_flow.matching.depth_source import DepthSource
from merg3r_flow.matching.matchers import Matcher, Matches
from merg3r_flow.matching.verify import (
    METHOD_BIDIRECTIONAL,
    METHOD_EPIPOLAR,
    METHOD_FUNDAMENTAL,
    METHOD_ONE_WAY,
    VerifyOptions,
    verify_fundamental,
    verify_with_depth_views,
)
from merg3r_flow.results import AlignedImages

#: Verified matches buffered before they are written as one Parquet row group (about 20 MiB).
MATCH_ROW_GROUP = 1_000_000


def match_and_verify(
    pairs: np.ndarray,
    chosen: np.ndarray,
    *,
    feats: FeatureStore,
    matcher: Matcher,
    reused: Mapping[tuple[int, int], np.ndarray],
    images: AlignedImages,
    depth: DepthSource,
    verify: VerifyOptions,
    fundamental_px: float,
    min_fundamental_inliers: int,
    out_path: Path,
    fundamental_fallback: bool = False,
) -> dict[str, list[Any]]:
    """Match and verify every pair; write the verified matches to ``out_path``.

    Args:
        pairs: [P, 2] image-id pairs (a < b).
        chosen: [P] id of the subset that chose each pair (-1: none).
        feats: every paired image's local features.
        matcher: matches two images' features.
        reused: (a, b) -> [M, 2] keypoint ids a subset's backend already verified; those
            pairs are not matched again.
        images: the registered images (cameras, intrinsics).
        depth: per registered image, its world-scaled depth (or None).
        verify: verification with cameras and depth.
        fundamental_px, min_fundamental_inliers: RANSAC fundamental matrix of pairs with an
            image that has no camera (threshold in original pixels, fewest inliers kept).
        out_path: the ``matches.parquet`` written (:class:`MatchRow`).
        fundamental_fallback: a pair of two registered images whose cameras keep fewer than
            ``min_fundamental_inliers`` of its matches is verified by a fundamental matrix
            instead, when that keeps more: the matches of a camera its subset misplaced then
            still reach the tracks, where ``track`` re-checks the camera.

    Returns:
        The columns of ``pairs.parquet`` (:class:`MatchPairRow`), one entry per pair, in order.
    """
    from merg3r_flow.progress import progress_bar
    from merg3r_flow.schemas.matching import MatchPairRow, MatchRow
    from merg3r_flow.store import TableWriter, table_writer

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
        table_writer(out_path, MatchRow) as out,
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
                if fundamental_fallback and v.verified < min_fundamental_inliers <= v.raw:
                    f = verify_fundamental(xa, xb, fundamental_px, min_fundamental_inliers)
                    v = f if f.verified > v.verified else v
            else:  # an image align left out: no camera to verify with yet
                v = verify_fundamental(xa, xb, fundamental_px, min_fundamental_inliers)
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
    return pair_cols
