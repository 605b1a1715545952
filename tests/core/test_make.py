"""`make scene=NAME`: runs the stale stages only; a second run runs no stage command."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from merg3r_flow.pipeline import default_pipeline
from tests.conftest import REPO_ROOT, tiny_turntable

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="GNU make not installed")

STAGES = tuple(default_pipeline().names)  # all nine


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_turntable(tmp_path_factory.mktemp("data") / "tiny")


def make(data: Path, work: Path, *flags: str, **variables: str) -> str:
    merg3r = Path(sys.executable).with_name("merg3r")
    args = [
        f"DATA={data}",
        f"WORK={work}",
        f"MERG3R={merg3r}",
        "EMBED_ARGS=--descriptor histogram --features sift",
        "PARTITION_ARGS=--subset-size 6 --overlap 2",
        "INFER_ARGS=--backend simulated",
        "BA_ARGS=--iterations 30",
    ]
    args += [f"{k}={v}" for k, v in variables.items()]
    proc = subprocess.run(
        ["make", "-C", str(REPO_ROOT), "--no-print-directory", *flags, *args],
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


def mtimes(work: Path, stages: tuple[str, ...] = STAGES) -> dict[str, int]:
    return {s: (work / s / "manifest.json").stat().st_mtime_ns for s in stages}


#: the staleness rules are the same for every stage: this test stops at align (fewer commands);
#: the fan-out test below runs all nine
UPTO = "align"
FIRST = STAGES[: STAGES.index(UPTO) + 1]


def test_make_runs_stale_stages_only(dataset: Path, tmp_path: Path) -> None:
    work = tmp_path / "work"
    assert ran(make(dataset, work, UPTO)) == list(FIRST)
    before = mtimes(work, FIRST)

    # nothing changed: no stage command at all, manifests untouched
    assert ran(make(dataset, work, UPTO)) == []
    assert mtimes(work, FIRST) == before

    # one stage's parameter: that stage and what depends on it
    out = make(dataset, work, UPTO, ORDER_ARGS="--k 4")
    assert ran(out)[:3] == ["order", "partition", "infer-subset"]
    assert "embed" not in ran(out)
    assert ran(make(dataset, work, UPTO, ORDER_ARGS="--k 4")) == []

    # a configuration-file change is a parameter change too
    (work / "merg3r.yaml").write_text("partition:\n  seed: 1\n")
    assert ran(make(dataset, work, UPTO, ORDER_ARGS="--k 4"))[:2] == ["partition", "infer-subset"]

    # an input image changed: everything reruns from embed
    image = sorted((dataset / "images").iterdir())[0]
    data = image.read_bytes()
    try:
        image.write_bytes(data + b"\0")  # same pixels, new file size and mtime
        os.utime(image)
        assert ran(make(dataset, work, UPTO, ORDER_ARGS="--k 4")) == list(FIRST)
    finally:
        image.write_bytes(data)


def subset_commands(output: str) -> list[str]:
    """The ``--subset K`` values of the per-subset infer-subset commands make ran, and their
    ``--device`` (``K`` or ``K@DEVICE``)."""
    out = []
    for line in output.splitlines():
        words = line.split()
        command = words[:1] and words[0].endswith("merg3r") and words[1:2] == ["infer-subset"]
        if command and "--subset" in words:
            k = words[words.index("--subset") + 1]
            dev = words[words.index("--device") + 1] if "--device" in words else None
            out.append(f"{k}@{dev}" if dev else k)
    return sorted(out)


def test_make_fans_out_one_target_per_subset(dataset: Path, tmp_path: Path) -> None:
    from merg3r_flow.schemas.artifacts import CatalogRow, SubsetRow
    from merg3r_flow.store import read_table

    work = tmp_path / "work"
    out = make(dataset, work, "-j2", DEVICES="cpu:0,cpu:1")
    subsets = read_table(work / "partition" / "subsets.parquet", SubsetRow).to_pylist()
    k = len({r["subset_id"] for r in subsets})
    assert k >= 2
    # one command per subset, devices assigned round-robin
    assert subset_commands(out) == sorted(f"{i}@cpu:{i % 2}" for i in range(k))
    assert ran(out) == list(STAGES)
    assert ran(make(dataset, work)) == []  # a no-op

    # change the pixels of one image: exactly the subsets that hold it rerun
    catalog = read_table(work / "embed" / "catalog.parquet", CatalogRow).to_pylist()
    members: dict[int, set[int]] = {}
    for r in subsets:
        members.setdefault(r["image_id"], set()).add(r["subset_id"])
    image_id = min(members, key=lambda i: (len(members[i]), i))
    relpath = next(r["relpath"] for r in catalog if r["image_id"] == image_id)
    image = dataset / "images" / relpath
    original = image.read_bytes()
    try:
        import numpy as np
        from PIL import Image

        pixels = np.array(Image.open(image))
        pixels[0, 0] = 255 - pixels[0, 0]
        Image.fromarray(pixels).save(image)
        out = make(dataset, work)
        assert subset_commands(out) == sorted(str(s) for s in members[image_id])
        assert ran(out)[-1] == "export"
    finally:
        image.write_bytes(original)
