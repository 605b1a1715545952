"""The stage modules, one per stage, each thin over engine functions.

``STAGES`` is the explicit, ordered registry that ``merg3r_flow.pipeline.default_pipeline`` uses.
"""

from __future__ import annotations

from merg3r_flow.pipeline import StageSpec
from merg3r_flow.stages import (
    align,
    bundle_adjust,
    embed,
    export,
    infer_subset,
    match,
    order,
    partition,
    track,
)

STAGES: tuple[StageSpec, ...] = (
    embed.SPEC,
    order.SPEC,
    partition.SPEC,
    infer_subset.SPEC,
    align.SPEC,
    match.SPEC,
    track.SPEC,
    bundle_adjust.SPEC,
    export.SPEC,
)
