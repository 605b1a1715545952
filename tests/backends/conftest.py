"""Fixtures of the backend tests: a tiny partitioned workspace for whole-network runs."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.backends.tiny import cli


@pytest.fixture(scope="module")
def tiny_partitioned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 10-frame turntable at 64x48, embedded, ordered and partitioned into subsets of 5
    sharing 1 frame: inputs for ``infer-subset`` with a real network on the CPU."""
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("tiny_partitioned")
    generate(
        SynthOptions(scene="turntable", num_frames=10, width=64, height=48, texture_size=32,
                     cloud_points=1000, seed=3),
        root / "data",
    )  # fmt: skip
    w = root / "w"
    assert cli("embed", w, "--images", root / "data" / "images", "--descriptor", "tiny") == 0
    assert cli("order", w) == 0
    assert cli("partition", w, "--subset-size", "5", "--overlap", "1") == 0
    return w
