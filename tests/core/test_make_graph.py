"""The Make rules state the stage graph a second time: they must agree with the registry."""

from __future__ import annotations

import re
from pathlib import Path

from merg3r_flow.pipeline import default_pipeline

STAGES_MK = Path(__file__).resolve().parents[2] / "workflows" / "make" / "stages.mk"


def make_rules() -> dict[str, tuple[str, tuple[str, ...]]]:
    """stage -> (rule kind, upstream stages) from the ``$(eval $(call ...))`` lines."""
    rules = {}
    pattern = re.compile(r"^\$\(eval \$\(call (merg3r_stage|merg3r_fanned),([^,]+),([^,]*),")
    for line in STAGES_MK.read_text().splitlines():
        m = pattern.match(line)
        if m:
            rules[m.group(2)] = (m.group(1), tuple(m.group(3).split()))
    return rules


def test_make_rules_follow_the_stage_registry() -> None:
    rules = make_rules()
    pipeline = default_pipeline()
    assert list(rules) == pipeline.names  # every stage, in run order
    for spec in pipeline.stages:
        kind, upstream = rules[spec.name]
        assert kind == ("merg3r_fanned" if spec.fanned else "merg3r_stage"), spec.name
        assert set(upstream) == set(spec.upstream), spec.name
