"""`make scene=NAME`: runs the stale stages only; a second run runs no stage command."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="GNU make not installed")

STAGES = ("embed", "order", "partition", "infer-subset", "align", "match", "track")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from merg3r_flow.synth import SynthOptions, generate

    out = tmp_path_factory.mktemp("data") / "tiny"
    generate(
        SynthOptions(
            scene="turntable",
            num_frames=12,
            width=64,
            height=48,
            texture_size=32,
            cloud_points=2000,
            seed=3,
        ),
        out,
    )
    return out


def make(data: Path, work: Path, **variables: str) -> str:
    merg3r = Path(sys.executable).with_name("merg3r")
    args = [
        f"DATA={data}",
        f"WORK={work}",
        f"MERG3R={merg3r}",
        "EMBED_ARGS=--backend histogram",
        "PARTITION_ARGS=--subset-size 6 --overlap 2",
        "INFER_ARGS=--backend simulated",
        "MATCH_ARGS=--features sift",
    ]
    args += [f"{k}={v}" for k, v in variables.items()]
    proc = subprocess.run(
        ["make", "-C", str(REPO_ROOT), "--no-print-directory", *args],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def ran(output: str) -> list[str]:
    """Stage commands that make executed (recipe lines echoed by make)."""
    return [
        s
        for s in STAGES
        if any(
            line.split()[1:2] == [s]
            for line in output.splitlines()
            if line.split() and line.split()[0].endswith("merg3r")
        )
    ]


def mtimes(work: Path) -> dict[str, int]:
    return {s: (work / s / "manifest.json").stat().st_mtime_ns for s in STAGES}


def test_make_runs_stale_stages_only(dataset: Path, tmp_path: Path) -> None:
    work = tmp_path / "work"
    assert ran(make(dataset, work)) == list(STAGES)
    before = mtimes(work)

    # nothing changed: no stage command at all, manifests untouched
    assert ran(make(dataset, work)) == []
    assert mtimes(work) == before

    # one stage's parameter: that stage and what depends on it
    out = make(dataset, work, ORDER_ARGS="--k 4")
    assert ran(out)[:3] == ["order", "partition", "infer-subset"]
    assert "embed" not in ran(out)
    assert ran(make(dataset, work, ORDER_ARGS="--k 4")) == []

    # a configuration-file change is a parameter change too
    (work / "merg3r.yaml").write_text("partition:\n  seed: 1\n")
    assert ran(make(dataset, work, ORDER_ARGS="--k 4"))[:2] == ["partition", "infer-subset"]

    # an input image changed: everything reruns from embed
    image = sorted((dataset / "images").iterdir())[0]
    data = image.read_bytes()
    try:
        image.write_bytes(data + b"\0")  # same pixels, new file size and mtime
        os.utime(image)
        assert ran(make(dataset, work, ORDER_ARGS="--k 4")) == list(STAGES)
    finally:
        image.write_bytes(data)
