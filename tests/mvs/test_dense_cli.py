"""Dense depth from the CLI: ``merg3r run`` with the colmap backend's stereo switched on reruns
exactly the stages after the change and exports a dense cloud instead of the sparse points'."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.io.ply import read_ply
from merg3r_flow.schemas.artifacts import SubsetPredictionGroup
from merg3r_flow.store import open_zarr

DENSE = "infer-subset.backend_options.dense.enabled=true"
#: one mapper thread: COLMAP's multi-threaded mapping is not deterministic, and the comparison at
#: the end (every frame registered with and without dense depth) must not hang on thread timing
#: (it once registered 19 of 20 under a loaded CI machine)
ONE_THREAD = ("--set", "infer-subset.backend_options.num_threads=1")


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


def _manifest_time(w: Path, stage: str) -> str:
    return json.loads((w / stage / "manifest.json").read_text())["finished_at"]


@pytest.fixture(scope="module")
def sparse_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("dense_cli")
    generate(
        SynthOptions(scene="room", num_frames=20, width=160, height=120, texture_size=256,
                     cloud_points=5000, seed=4),
        root / "data",
    )  # fmt: skip
    w = root / "sparse"
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli(
            "run",
            root / "data" / "images",
            "-w",
            w,
            "--set",
            "partition.subset_size=12",
            *ONE_THREAD,
        )
    assert code == 0
    return root, w, err.getvalue()


def test_dense_run_reruns_from_infer_subset_and_fills_the_cloud(
    sparse_run: tuple[Path, Path, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root, sparse, sparse_log = sparse_run
    assert "dense stereo off" in sparse_log and "dense.enabled: true" in sparse_log
    w = tmp_path / "dense"
    shutil.copytree(sparse, w)
    before = {s: _manifest_time(w, s) for s in ("embed", "order", "partition", "infer-subset")}
    capsys.readouterr()
    assert cli("run", root / "data" / "images", "-w", w, "--set", "partition.subset_size=12",
               "--set", DENSE, *ONE_THREAD) == 0  # fmt: skip
    out = capsys.readouterr()
    assert "dense stereo off" not in out.err
    assert "dense depth: plane sweep" in out.err
    for stage in ("embed", "order", "partition"):
        assert _manifest_time(w, stage) == before[stage], f"{stage} reran"
    assert _manifest_time(w, "infer-subset") != before["infer-subset"]
    units = sorted((w / "infer-subset").glob("subset_*"))
    assert len(units) >= 2
    for unit in units:
        group, attrs = open_zarr(unit / "prediction.zarr", SubsetPredictionGroup)
        assert attrs.backend_options["dense"]["enabled"] is True
        reg = np.asarray(group["registered"])
        assert attrs.info["dense_frames"] >= 0.8 * reg.sum()
        assert (np.asarray(group["depth"])[reg] > 0).mean() > 0.3
        sparse_group, _ = open_zarr(sparse / "infer-subset" / unit.name / "prediction.zarr",
                                    SubsetPredictionGroup)  # fmt: skip
        assert (np.asarray(sparse_group["depth"])[reg] > 0).mean() < 0.1
    dense_points = len(read_ply(w / "export" / "dense.ply")["xyz"])
    sparse_points = len(read_ply(sparse / "export" / "dense.ply")["xyz"])
    assert dense_points > 5 * sparse_points
    # the same setting again: nothing is stale
    capsys.readouterr()
    assert cli("run", root / "data" / "images", "-w", w, "--set", "partition.subset_size=12",
               "--set", DENSE, *ONE_THREAD) == 0  # fmt: skip
    assert "dense depth" not in capsys.readouterr().err
    # and the cameras are as good as without it
    auc = {}
    for name, ws in (("dense", w), ("sparse", sparse)):
        assert cli("eval", ws, "-r", root / "data") == 0
        metrics = json.loads((ws / "eval" / "metrics.json").read_text())
        assert metrics["num_registered"] == 20
        auc[name] = metrics["cameras"]["auc"]["AUC@30"]
    assert auc["dense"] >= auc["sparse"] - 2.0, auc
