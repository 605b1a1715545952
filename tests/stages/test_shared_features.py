"""One extraction: embed's local features serve the colmap backend and match, whose verified
within-subset matches match reuses; staleness of the shared features is exact.

A 30-frame room orbit (320 x 240) in three subsets, reconstructed by the colmap backend.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.pipeline import default_pipeline

pytest.importorskip("pycolmap")

BASE = [
    "--set", "partition.subset_size=14", "--set", "export.dense=false",
    "--set", "infer-subset.backend_options={features: embed, num_threads: 1}",
]  # fmt: skip


def cli(*argv: object) -> int:
    return run_cli(build_app(default_pipeline), [str(a) for a in argv])


def manifest(w: Path, stage: str) -> dict:
    return json.loads((w / stage / "manifest.json").read_text())


def metrics(w: Path, data: Path) -> dict:
    assert cli("eval", w, "--reference", data) == 0
    return json.loads((w / "eval" / "metrics.json").read_text())


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("shared")
    data = root / "data"
    generate(
        SynthOptions(scene="room", num_frames=30, width=320, height=240, seed=1),
        data,
    )
    w = root / "w"
    assert cli("run", data / "images", "-w", w, *BASE, "--set", "embed.features=sift") == 0
    return data, w


def test_one_extraction_serves_every_stage(scene: tuple[Path, Path]) -> None:
    _data, w = scene
    assert (w / "embed" / "features.zarr").is_dir()
    assert not (w / "match" / "features.zarr").exists()
    units = sorted((w / "infer-subset").glob("subset_*"))
    assert len(units) >= 2
    for unit in units:  # each subset handed its verified matches on
        assert (unit / "pairs.parquet").is_file() and (unit / "matches.parquet").is_file()
    match = manifest(w, "match")["summary"]
    # within-subset pairs reused, the pseudo-video pairs across subsets matched here
    assert 0 < match["reused_pairs"] < match["pairs"]
    assert manifest(w, "embed")["summary"]["features"] == "sift"


def test_reused_matches_give_the_model_of_separate_extraction(
    scene: tuple[Path, Path], tmp_path: Path
) -> None:
    """Separate extraction (COLMAP's own SIFT in each subset, match's own matching of every
    pair) against the shared features and reused matches: registered images within 1, AUC@30
    within 3 points, ATE within a factor of 2 (COLMAP on one thread: bitwise reproducible)."""
    data, w = scene
    alone = tmp_path / "alone"
    settings = [
        "--set", "infer-subset.backend_options={features: sift, num_threads: 1}",
        "--set", "match.reuse_subset_matches=false",
        "--set", "embed.features=sift",
    ]  # fmt: skip
    assert cli("run", data / "images", "-w", alone, *BASE, *settings) == 0
    assert manifest(alone, "match")["summary"]["reused_pairs"] == 0
    shared, separate = metrics(w, data), metrics(alone, data)
    assert abs(shared["num_registered"] - separate["num_registered"]) <= 1
    auc = (shared["cameras"]["auc"]["AUC@30"], separate["cameras"]["auc"]["AUC@30"])
    assert abs(auc[0] - auc[1]) <= 3.0 and min(auc) > 90.0
    ate = (shared["cameras"]["trajectory"]["ate"], separate["cameras"]["trajectory"]["ate"])
    assert max(ate) <= 2.0 * min(ate) + 1e-3


def test_changing_the_feature_extraction_reruns_exactly_what_reads_it(
    scene: tuple[Path, Path], tmp_path: Path
) -> None:
    """With a global descriptor that does not read the local features (histogram), a new
    max_keypoints reruns embed, partition (its stride: auto reads the features), the subsets
    (they reconstruct from the features) and what follows; order's output is unchanged, and
    so are the subsets' members here (stride 1 either way)."""
    data, src = scene
    w = tmp_path / "w"
    shutil.copytree(src, w)
    fixed = [*BASE, "--set", "embed.features=sift", "--set", "embed.descriptor=histogram"]
    assert cli("run", data / "images", "-w", w, *fixed) == 0  # the histogram baseline
    before = {s: manifest(w, s)["finished_at"] for s in ("order", "partition", "infer-subset")}
    subsets = (w / "partition" / "subsets.parquet").read_bytes()
    assert cli("run", data / "images", "-w", w, *fixed, "--set", "embed.max_keypoints=1000") == 0
    after = {s: manifest(w, s)["finished_at"] for s in before}
    assert manifest(w, "embed")["params"]["max_keypoints"] == 1000
    assert after["partition"] != before["partition"]  # partition reads embed's features
    assert (w / "partition" / "subsets.parquet").read_bytes() == subsets
    assert after["infer-subset"] != before["infer-subset"]  # the subsets read the features
