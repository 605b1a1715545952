"""The engine of the ``match`` stage: pair selection, descriptor matching, verification."""

from __future__ import annotations

from merg3r_flow.matching.matchers import (
    Matcher,
    MatcherOptions,
    Matches,
    make_matcher,
    mutual_nn_ratio,
)
from merg3r_flow.matching.pairs import PairList, pseudo_video_pairs, subset_knn_pairs
from merg3r_flow.matching.verify import (
    DepthView,
    Verification,
    VerifyOptions,
    sample_depth,
    verify_matches,
    verify_with_depth_views,
)

__all__ = [
    "DepthView",
    "Matcher",
    "MatcherOptions",
    "Matches",
    "PairList",
    "Verification",
    "VerifyOptions",
    "make_matcher",
    "mutual_nn_ratio",
    "pseudo_video_pairs",
    "sample_depth",
    "subset_knn_pairs",
    "verify_matches",
    "verify_with_depth_views",
]
