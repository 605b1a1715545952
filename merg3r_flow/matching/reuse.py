"""The matches a subset's backend already verified, reused by ``match`` instead of matching again.

The colmap backend matches and verifies the pairs of its subset on embed's local features and
writes them to ``infer-subset/subset_KKKK/pairs.parquet`` and ``matches.parquet``
(:class:`SubsetPairRow`, :class:`SubsetMatchRow`); keypoint ids index ``embed/features.zarr``
exactly as ``match``'s own matches do. A pair matched in several subsets (frames shared by
overlapping subsets) takes the result with most inliers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def pair_keys(pairs: np.ndarray) -> np.ndarray:
    """[P] int64 keys of [P, 2] image-id pairs (a < b), ids below 2^31."""
    p = np.asarray(pairs, np.int64).reshape(-1, 2)
    return (p[:, 0] << 32) | p[:, 1]


def subset_matches(infer_dir: Path, wanted: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """(image_a, image_b) -> [M, 2] int32 verified keypoint ids, for each of the ``wanted``
    [P, 2] pairs (a < b) that some subset matched itself (M = 0: it failed there).

    Only the wanted pairs' rows are kept, one subset at a time, so memory follows the pairs
    that ``match`` needs, not every pair of every subset.
    """
    from merg3r_flow.artifacts import artifact_path, unit_dirs
    from merg3r_flow.schemas.matching import SubsetMatchRow, SubsetPairRow
    from merg3r_flow.store import column_numpy, read_table

    want = np.unique(pair_keys(wanted))
    best: dict[tuple[int, int], np.ndarray] = {}
    for unit in unit_dirs(infer_dir, "infer-subset"):
        pairs_path = artifact_path(unit, "infer-subset", "pairs")
        if not pairs_path.is_file():
            continue  # a backend that did not match on embed's features
        pairs = read_table(pairs_path, SubsetPairRow)
        keys = pair_keys(
            np.stack(
                [column_numpy(pairs.column("image_a")), column_numpy(pairs.column("image_b"))], 1
            )
        )
        inliers = column_numpy(pairs.column("inliers"))
        hit = np.isin(keys, want)
        if not hit.any():
            continue
        table = read_table(artifact_path(unit, "infer-subset", "matches"), SubsetMatchRow)
        a = column_numpy(table.column("image_a")).astype(np.int64)
        b = column_numpy(table.column("image_b")).astype(np.int64)
        kp = np.stack([column_numpy(table.column("kp_a")), column_numpy(table.column("kp_b"))], 1)
        row_keys = (a << 32) | b
        keep = np.isin(row_keys, keys[hit])
        row_keys, kp = row_keys[keep], kp[keep].astype(np.int32)
        order = np.argsort(row_keys, kind="stable")
        row_keys, kp = row_keys[order], kp[order]
        for key, count in zip(keys[hit].tolist(), inliers[hit].tolist(), strict=True):
            pair = (key >> 32, key & 0xFFFFFFFF)
            if pair in best and len(best[pair]) >= count:
                continue
            lo, hi = np.searchsorted(row_keys, [key, key + 1])
            best[pair] = kp[lo:hi]
    return best
