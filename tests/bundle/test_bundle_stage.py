"""bundle-adjust end to end on a tiny synthetic scene.

synth (16 frames) -> embed (histogram) -> order -> partition -> infer-subset (simulated, with pose
and focal noise) -> align -> match (sift) -> track -> bundle-adjust; the artifacts are read back
and checked, a second run is a no-op, and the solver and intrinsics options run through the CLI.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.pipeline import Pipeline
from merg3r_flow.runner import run_stage
from merg3r_flow.schemas.artifacts import AlignedCameraRow, CatalogRow
from merg3r_flow.schemas.bundle import (
    BACameraRow,
    BAHistoryRow,
    BAObservationRow,
    BAPointRow,
    BAStats,
)
from merg3r_flow.schemas.matching import ObservationRow, TrackRow
from merg3r_flow.stages import STAGES, bundle_adjust
from merg3r_flow.store import read_json, read_table
from merg3r_flow.workspace import Workspace

# the registry lists bundle-adjust once the lead registers it; until then, add it here
PIPELINE = Pipeline(
    STAGES if any(s.name == "bundle-adjust" for s in STAGES) else (*STAGES, bundle_adjust.SPEC)
)


def cli(*argv: object) -> int:
    return run_cli(build_app(lambda: PIPELINE), [str(a) for a in argv])


def summary(w: Path, stage: str) -> dict:
    return json.loads((w / stage / "manifest.json").read_text())["summary"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("bundle")
    data = root / "data"
    generate(
        SynthOptions(scene="room", num_frames=16, width=160, height=120, texture_size=128, seed=0),
        data,
    )
    w = root / "w"
    assert (
        cli(
            "embed",
            w,
            "--images",
            data / "images",
            "--descriptor",
            "histogram",
            "--features",
            "sift",
        )
        == 0
    )
    assert cli("order", w) == 0
    assert cli("partition", w, "--subset-size", "10", "--overlap", "4") == 0
    noise = {"rotation_noise_deg": 0.5, "translation_noise": 0.005, "focal_error": 0.03}
    (w / "merg3r.yaml").write_text(json.dumps({"infer-subset": {"backend_options": noise}}))
    assert cli("infer-subset", w, "--backend", "simulated") == 0
    assert cli("align", w) == 0
    assert cli("match", w) == 0
    assert cli("track", w) == 0
    assert cli("bundle-adjust", w) == 0
    return w


def test_artifacts_and_errors_go_down(scene: Path) -> None:
    w = scene
    aligned = read_table(w / "align" / "cameras.parquet", AlignedCameraRow).to_pylist()
    cams = read_table(w / "bundle-adjust" / "cameras.parquet", BACameraRow).to_pylist()
    assert [c["image_id"] for c in cams] == sorted(a["image_id"] for a in aligned)
    reg = {a["image_id"]: a["registered"] for a in aligned}
    assert all(c["registered"] == reg[c["image_id"]] for c in cams) and sum(reg.values()) >= 12
    for c in cams:
        if c["registered"]:
            K = np.reshape(c["K"], (3, 3))
            assert c["model"] == "PINHOLE" and c["k1"] == 0.0 and K[0, 0] > 0
            assert c["camera_id"] >= 1 and np.isfinite(c["cam_from_world"]).all()

    track_obs = read_table(w / "track" / "observations.parquet", ObservationRow)
    tracks = read_table(w / "track" / "tracks.parquet", TrackRow)
    obs = read_table(w / "bundle-adjust" / "observations.parquet", BAObservationRow).to_pydict()
    assert obs["track_id"] == track_obs.column("track_id").to_pylist()  # every one, in order
    assert obs["keypoint_id"] == track_obs.column("keypoint_id").to_pylist()
    kept = np.asarray(obs["kept"])
    before, after = np.asarray(obs["error_before"]), np.asarray(obs["error_after"])
    assert kept.mean() > 0.95
    print("BA error, px: before", np.mean(before[kept]), "after", np.mean(after[kept]))
    assert np.mean(after[kept]) < 0.7 * np.mean(before[kept])
    assert np.median(after[kept]) < np.median(before[kept])

    points = read_table(w / "bundle-adjust" / "points.parquet", BAPointRow).to_pydict()
    assert 0 < len(points["track_id"]) <= tracks.num_rows
    per_track = np.bincount(np.asarray(obs["track_id"])[kept], minlength=tracks.num_rows)
    assert points["length"] == per_track[points["track_id"]].tolist()
    assert min(points["length"]) >= 2

    stats = read_json(w / "bundle-adjust" / "stats.json", BAStats)
    assert stats.solver == "lm" and 1 <= stats.iterations <= 20  # the default solver
    assert stats.observations == len(kept) and stats.observations_kept == int(kept.sum())
    assert stats.after.mean == pytest.approx(float(np.mean(after[kept])), rel=1e-4)
    assert stats.after.mean < stats.before.mean and stats.points == len(points["track_id"])
    history = read_table(w / "bundle-adjust" / "history.parquet", BAHistoryRow).to_pydict()
    assert history["iteration"] == list(range(stats.iterations + 1))  # one row an iteration
    assert history["mean_error"][-1] < history["mean_error"][0]
    s = summary(w, "bundle-adjust")
    assert s["after_mean_px"] < s["before_mean_px"] and s["observations"] == len(kept)
    # one synthetic camera (one size, no EXIF): one set of intrinsics by default
    assert stats.intrinsics_groups == 1 and stats.shared_intrinsics
    cams = read_table(w / "bundle-adjust" / "cameras.parquet", BACameraRow).to_pylist()
    assert {c["camera_id"] for c in cams if c["registered"]} == {1}


def test_second_run_is_fresh(scene: Path) -> None:
    outcome = run_stage(Workspace(scene), PIPELINE, "bundle-adjust")
    assert not outcome.ran and outcome.reason == "fresh"


def test_ceres_and_known_intrinsics_through_the_cli(scene: Path, tmp_path: Path) -> None:
    from merg3r_flow.geometry.cameras import CameraSet
    from merg3r_flow.io.colmap import write_colmap_model
    from merg3r_flow.results import aligned_cameras

    w = scene
    adam_after = read_json(w / "bundle-adjust" / "stats.json", BAStats).after.mean
    assert cli("bundle-adjust", w, "--solver", "ceres", "--prefilter-px", "20") == 0
    stats = read_json(w / "bundle-adjust" / "stats.json", BAStats)
    assert stats.solver == "ceres" and stats.after.mean <= adam_after + 0.05
    assert summary(w, "bundle-adjust")["ceres_loss"] == "CAUCHY"
    # per-image intrinsics from the command line
    assert cli("bundle-adjust", w, "--shared-intrinsics", "false") == 0
    stats = read_json(w / "bundle-adjust" / "stats.json", BAStats)
    assert stats.intrinsics_groups == stats.images and not stats.shared_intrinsics
    assert cli("bundle-adjust", w, "--shared-intrinsics", "sometimes") == 2

    cameras = aligned_cameras(w)  # the aligned cameras as a COLMAP model, catalogue names
    model = tmp_path / "known"
    write_colmap_model(model, cameras)
    partial = tmp_path / "partial"  # a model that misses an image is refused
    write_colmap_model(
        partial,
        CameraSet(
            cameras.names[1:],
            cameras.cam_from_world[1:],
            cameras.K[1:],
            cameras.width[1:],
            cameras.height[1:],
        ),
    )
    assert cli("bundle-adjust", w, "--intrinsics-from", partial) == 2
    assert cli("bundle-adjust", w, "--intrinsics-from", model, "--iterations", "50") == 0
    rows = read_table(w / "bundle-adjust" / "cameras.parquet", BACameraRow).to_pylist()
    K = {c["image_id"]: c["K"] for c in rows if c["registered"]}
    catalog = read_table(w / "embed" / "catalog.parquet", CatalogRow).to_pylist()
    names = {r["relpath"]: r["image_id"] for r in catalog}
    for name, k_known in zip(cameras.names, cameras.K, strict=True):
        np.testing.assert_allclose(np.reshape(K[names[name]], (3, 3)), k_known, atol=1e-9)
    assert summary(w, "bundle-adjust")["intrinsics"].endswith("(fixed)")
    # PNG images carry no EXIF; ceres cannot take a focal prior
    assert cli("bundle-adjust", w, "--intrinsics-from", "exif") == 2
    assert cli("bundle-adjust", w, "--solver", "ceres", "--intrinsics-from", "exif",
               "--intrinsics-mode", "prior") == 2  # fmt: skip
