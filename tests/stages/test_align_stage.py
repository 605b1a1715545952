"""align end to end: synth -> embed -> order -> partition -> infer-subset (simulated) -> align.

The simulated backend returns the true cameras and depth of a synthetic house walk in a random
Sim(3) gauge per subset (log-uniform scale 0.2..5), with per-frame pose noise and
multiplicative depth noise; these tests check that ``align`` undoes the gauges.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.geometry.sim3 import umeyama
from merg3r_flow.io.reference import load_reference
from merg3r_flow.schemas.artifacts import (
    AlignedCameraRow,
    AlignedPairRow,
    AlignedSubsetRow,
    CatalogRow,
    SubsetPredictionGroup,
)
from merg3r_flow.store import open_zarr, read_table

DISTRACTORS = 3


def cli(*argv: object) -> int:
    return run_cli(build_app(), [str(a) for a in argv])


@pytest.fixture(scope="module")
def partitioned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("align")
    data = root / "data"
    generate(
        SynthOptions(
            scene="house", num_frames=120, width=160, height=120, distractors=DISTRACTORS, seed=1
        ),
        data,
    )
    w = root / "w"
    assert cli("embed", w, "--images", data / "images", "--backend", "histogram") == 0
    assert cli("order", w) == 0
    assert cli("partition", w, "--subset-size", "30", "--overlap", "5") == 0
    return data, w


def _workspace(src: Path, dst: Path, backend_options: dict | None = None) -> Path:
    shutil.copytree(src, dst)
    if backend_options:
        (dst / "merg3r.yaml").write_text(
            json.dumps({"infer-subset": {"backend_options": backend_options}})
        )
    assert cli("infer-subset", dst, "--backend", "simulated") == 0
    return dst


def _infos(w: Path) -> dict[int, dict]:
    out = {}
    for unit in sorted((w / "infer-subset").glob("subset_*")):
        _, attrs = open_zarr(unit / "prediction.zarr", SubsetPredictionGroup)
        out[attrs.subset_id] = dict(attrs.info)
    return out


def _ate(w: Path, data: Path, exclude: set[int] = frozenset()) -> float:
    """RMSE of the aligned camera centres after a Sim(3) fit to the truth (truth's units)."""
    cams = read_table(w / "align" / "cameras.parquet", AlignedCameraRow).to_pylist()
    names = {
        r["image_id"]: r["relpath"]
        for r in read_table(w / "embed" / "catalog.parquet", CatalogRow).to_pylist()
    }
    ref = load_reference(data).cameras
    index = ref.index()
    pred, true = [], []
    for r in cams:
        if not r["registered"] or r["image_id"] in exclude:
            continue
        P = np.array(r["cam_from_world"]).reshape(3, 4)
        pred.append(-P[:, :3].T @ P[:, 3])
        T = ref.cam_from_world[index[names[r["image_id"]]]]
        true.append(-T[:, :3].T @ T[:, 3])
    pred, true = np.array(pred), np.array(true)
    s, R, t = umeyama(pred, true)
    return float(np.sqrt(np.mean(np.sum((s * pred @ R.T + t - true) ** 2, axis=1))))


@pytest.fixture(scope="module")
def clean(partitioned: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    _, w = partitioned
    return _workspace(w, tmp_path_factory.mktemp("clean") / "w")


def test_mild_noise_aligns_densely_and_close_to_the_injected_noise(
    partitioned: tuple[Path, Path], clean: Path
) -> None:
    data, _ = partitioned
    assert cli("align", clean) == 0
    subsets = read_table(clean / "align" / "subsets.parquet", AlignedSubsetRow).to_pylist()
    pairs = read_table(clean / "align" / "pairs.parquet", AlignedPairRow).to_pylist()
    cams = read_table(clean / "align" / "cameras.parquet", AlignedCameraRow).to_pylist()
    assert len(subsets) >= 4 and all(s["aligned"] for s in subsets)
    assert sum(s["is_reference"] for s in subsets) == 1
    assert len(pairs) >= len(subsets) - 1
    dense = [p for p in pairs if p["method"] == "dense-irls"]
    assert len(dense) >= 0.8 * len(pairs), [p["reason"] for p in pairs]
    assert all(p["inlier_fraction"] > 0.9 for p in dense)
    # distractors: in the catalogue, never registered by the simulated backend, and stay so
    unregistered = [c for c in cams if not c["registered"]]
    assert len(unregistered) >= DISTRACTORS
    assert all(c["cam_from_world"] is None and c["source_subsets"] == [] for c in unregistered)
    registered = [c for c in cams if c["registered"]]
    assert all(np.all(np.isfinite(c["cam_from_world"])) for c in registered)

    assert cli("eval", clean, "-r", data) == 0
    metrics = json.loads((clean / "eval" / "metrics.json").read_text())
    info = next(iter(_infos(clean).values()))
    sigma_t = 0.01 * float(info["scene_scale"])  # the backend's default translation noise
    ate = metrics["cameras"]["trajectory"]["ate"]
    assert ate == pytest.approx(_ate(clean, data), rel=1e-3)
    assert sigma_t * 0.5 < ate < 4.0 * sigma_t, (ate, sigma_t)
    assert metrics["cameras"]["trajectory"]["rre"] < 4.0  # degrees; 1 deg injected per frame


def test_chain_solver_runs(partitioned: tuple[Path, Path], clean: Path, tmp_path: Path) -> None:
    data, _ = partitioned
    w = tmp_path / "w"
    shutil.copytree(clean, w)
    assert cli("align", w, "--solver", "chain") == 0
    subsets = read_table(w / "align" / "subsets.parquet", AlignedSubsetRow).to_pylist()
    assert all(s["aligned"] for s in subsets)
    sigma_t = 0.01 * float(next(iter(_infos(w).values()))["scene_scale"])
    assert _ate(w, data) < 4.0 * sigma_t


def test_catastrophic_frames_stay_bounded(
    partitioned: tuple[Path, Path], clean: Path, tmp_path: Path
) -> None:
    data, w = partitioned
    # 10% of the frames of every subset get a random pose, and their confidence does not
    # reveal them (confidence_floor = 1): the dense fits must reject them by their residuals
    bad = _workspace(w, tmp_path / "bad", {"outlier_rate": 0.1, "confidence_floor": 1.0})
    outliers = {
        int(i) for info in _infos(bad).values() for i in json.loads(info["outlier_image_ids"])
    }
    assert outliers
    assert cli("align", bad) == 0
    subsets = read_table(bad / "align" / "subsets.parquet", AlignedSubsetRow).to_pylist()
    assert all(s["aligned"] for s in subsets)
    sigma_t = 0.01 * float(next(iter(_infos(bad).values()))["scene_scale"])
    # the outlier frames' own cameras are wrong by construction: judge the others
    ate = _ate(bad, data, outliers)
    assert ate < 4.0 * sigma_t, (ate, sigma_t, _ate(clean, data, outliers))


def test_reference_option(clean: Path, tmp_path: Path) -> None:
    import shutil

    w = tmp_path / "w"
    shutil.copytree(clean, w)
    assert cli("align", w, "--reference", 2, "--force") == 0
    subsets = read_table(w / "align" / "subsets.parquet", AlignedSubsetRow).to_pylist()
    ref = [s for s in subsets if s["is_reference"]]
    assert [s["subset_id"] for s in ref] == [2]
    assert ref[0]["scale"] == pytest.approx(1.0) and ref[0]["translation"] == [0.0, 0.0, 0.0]
