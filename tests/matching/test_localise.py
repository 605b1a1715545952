"""Registering the images align left out: lost-image pairs, fundamental verification, absolute
pose against the tracks, and the whole path through match -> track -> bundle-adjust -> export.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.cli.app import build_app, run_cli
from merg3r_flow.matching.pairs import lost_image_pairs
from merg3r_flow.matching.verify import METHOD_FUNDAMENTAL, verify_fundamental
from merg3r_flow.pipeline import Pipeline
from merg3r_flow.stages import STAGES
from merg3r_flow.tracks.localise import LocaliseOptions, intrinsics_guess, localise_image

PIPELINE = Pipeline(STAGES)


def cli(*argv: object) -> int:
    return run_cli(build_app(lambda: PIPELINE), [str(a) for a in argv])


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """[3, 4] cam_from_world of a camera at ``centre`` looking at ``target`` (OpenCV axes)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ centre)[:, None]], axis=1)


def _project(cam: np.ndarray, K: np.ndarray, X: np.ndarray) -> np.ndarray:
    x = X @ cam[:, :3].T + cam[:, 3]
    uv = x @ K.T
    return uv[:, :2] / uv[:, 2:]


K_TRUE = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])


def test_lost_image_pairs_pick_the_most_similar_registered_and_lost_images() -> None:
    # 1-D descriptors on a circle: image i at angle 0.1 i, similarity falls with distance
    ang = 0.1 * np.arange(10)
    desc = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    lost = np.array([4, 7])
    registered = np.array([0, 1, 2, 3, 5, 6, 8, 9])
    pairs = lost_image_pairs(lost, registered, desc, k=2)
    got = {tuple(p) for p in pairs.pairs.tolist()}
    # 4: registered neighbours 3 and 5; 7: 6 and 8; lost-lost: 4-7 (each other's only one)
    assert got == {(3, 4), (4, 5), (6, 7), (7, 8), (4, 7)}
    assert np.all(pairs.pairs[:, 0] < pairs.pairs[:, 1]) and np.all(pairs.subset == -1)
    assert len(lost_image_pairs(np.zeros(0, np.int64), registered, desc, 3)) == 0
    assert len(lost_image_pairs(lost, registered, desc, 0)) == 0


def test_fundamental_verification_keeps_the_geometric_matches() -> None:
    rng = np.random.default_rng(0)
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (300, 3))
    cam0 = _look_at(np.array([0.0, -6.0, 0.5]), np.array([0.0, 0.0, 6.0]))
    cam1 = _look_at(np.array([1.5, -6.0, 0.5]), np.array([0.0, 0.0, 6.0]))
    X = X @ np.diag([1, 1, 1])
    # points in front of both cameras
    x0, x1 = _project(cam0, K_TRUE, X), _project(cam1, K_TRUE, X)
    x1_noisy = x1 + rng.normal(0, 0.3, x1.shape)
    bad = rng.random(300) < 0.3
    x1_noisy[bad] = rng.uniform([0, 0], [640, 480], (int(bad.sum()), 2))
    v = verify_fundamental(x0, x1_noisy, threshold_px=3.0, min_inliers=15)
    assert v.raw == 300 and np.all(v.method == METHOD_FUNDAMENTAL)
    precision = (v.mask & ~bad).sum() / max(v.mask.sum(), 1)
    recall = (v.mask & ~bad).sum() / (~bad).sum()
    assert precision > 0.95 and recall > 0.9, (precision, recall)
    # too few matches: nothing kept, never an exception
    few = verify_fundamental(x0[:10], x1[:10], 3.0, min_inliers=15)
    assert few.verified == 0 and not few.mask.any()
    rand = verify_fundamental(rng.uniform(0, 640, (200, 2)), rng.uniform(0, 640, (200, 2)), 1.0, 60)
    assert rand.verified == 0


@pytest.mark.parametrize("known_focal", [True, False])
def test_localise_image_recovers_pose_and_focal(known_focal: bool) -> None:
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -1, -1], [1, 1, 1], (200, 3))
    cam = _look_at(np.array([0.5, -5.0, 1.0]), np.zeros(3))
    xy = _project(cam, K_TRUE, X) + rng.normal(0, 0.5, (200, 2))
    xy[:50] = rng.uniform([0, 0], [640, 480], (50, 2))  # 25% outliers
    guess = K_TRUE.copy()
    guess[0, 0] = guess[1, 1] = 560.0  # a registered camera of the same size, 12% off
    result = localise_image(xy, X, 640, 480, guess if known_focal else None, LocaliseOptions())
    assert result.ok, result.reason
    assert result.correspondences == 200 and result.inliers[50:].mean() > 0.95
    assert result.inliers[:50].mean() < 0.2
    R_err = result.cam_from_world[:, :3] @ cam[:, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)))
    centre = -cam[:, :3].T @ cam[:, 3]
    got_centre = -result.cam_from_world[:, :3].T @ result.cam_from_world[:, 3]
    # 2% of the distance: with the focal length free, focal and distance trade off a little
    assert angle < 0.5 and np.linalg.norm(got_centre - centre) < 0.1
    assert abs(result.K[0, 0] - 500.0) < 10.0
    assert result.K[0, 2] == pytest.approx(319.5, abs=1e-6)  # OpenCV centres kept


def test_localise_image_says_why_it_fails() -> None:
    rng = np.random.default_rng(2)
    opts = LocaliseOptions(min_inliers=30)
    few = localise_image(rng.uniform(0, 640, (12, 2)), rng.normal(size=(12, 3)), 640, 480,
                         None, opts)  # fmt: skip
    assert not few.ok and "12 2D-3D correspondences" in few.reason
    assert "track.localise.min_inliers" in few.reason
    assert np.isnan(few.cam_from_world).all() and not few.inliers.any()
    X = rng.uniform([-1, -1, -1], [1, 1, 1], (100, 3)) + np.array([0.0, 0.0, 6.0])
    noise = localise_image(rng.uniform(0, 640, (100, 2)), X, 640, 480, K_TRUE, opts)
    assert not noise.ok and noise.reason


def test_intrinsics_guess_uses_registered_images_of_the_same_size() -> None:
    sizes = np.array([[640, 480], [640, 480], [1024, 768]])
    K = np.stack([K_TRUE, K_TRUE * [[1.2], [1.2], [1]], np.eye(3)])
    guess = intrinsics_guess(640, 480, sizes, K)
    assert guess is not None and guess[0, 0] == pytest.approx(550.0)
    assert intrinsics_guess(800, 600, sizes, K) is None


@pytest.fixture(scope="module")
def lossy(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A room orbit whose subsets lose about a fifth of the views (the simulated backend's
    ``unregistered_rate``, drawn per image: every subset holding a lost view loses it)."""
    from merg3r_flow.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp("lossy")
    data = root / "data"
    generate(
        SynthOptions(scene="room", num_frames=40, width=160, height=120, texture_size=128, seed=3),
        data,
    )
    w = root / "w"
    options = {"rotation_noise_deg": 0.2, "translation_noise": 0.002, "unregistered_rate": 0.2}
    (w).mkdir()
    (w / "merg3r.yaml").write_text(json.dumps({
        "infer-subset": {"backend": "simulated", "backend_options": options},
        "embed": {"features": "sift"}, "export": {"dense": False},
        "partition": {"subset_size": 20},
    }))  # fmt: skip
    assert cli("run", data / "images", "-w", w) == 0
    return data, w


def test_track_registers_the_images_align_left_out(lossy: tuple[Path, Path]) -> None:
    import pyarrow.parquet as pq

    from merg3r_flow.geometry.sim3 import apply_sim3, umeyama
    from merg3r_flow.io.reference import load_reference

    data, w = lossy
    aligned = pq.read_table(w / "align" / "cameras.parquet").to_pylist()
    lost = {r["image_id"] for r in aligned if not r["registered"]}
    assert 4 <= len(lost) <= 14  # about 20% of 40
    rows = pq.read_table(w / "track" / "cameras.parquet").to_pylist()
    assert {r["image_id"] for r in rows} == lost
    ok = [r for r in rows if r["registered"]]
    assert len(ok) >= len(lost) - 1, rows
    for r in rows:
        assert (r["reason"] is None) == r["registered"]
        assert r["inliers"] <= r["correspondences"]
    # the pairs that found them were verified by a fundamental matrix
    pairs = pq.read_table(w / "match" / "pairs.parquet").to_pylist()
    with_lost = [p for p in pairs if p["image_a"] in lost or p["image_b"] in lost]
    assert with_lost and all(p["subset"] is None for p in with_lost)
    assert all(p["fundamental"] == p["verified_matches"] for p in with_lost)
    assert sum(p["verified_matches"] for p in with_lost) > 0

    # the localised cameras sit where the ground truth says, in align's world frame
    ref = load_reference(data).cameras
    index = ref.index()
    catalog = {r["image_id"]: r["relpath"] for r in pq.read_table(w / "embed" / "catalog.parquet")
               .to_pylist()}  # fmt: skip

    def centre(cam: list[float]) -> np.ndarray:
        m = np.asarray(cam).reshape(3, 4)
        return -m[:, :3].T @ m[:, 3]

    reg = [r for r in aligned if r["registered"]]
    gt_centre = {i: centre(ref.cam_from_world[index[catalog[i]]].reshape(-1)) for i in catalog}
    sim = umeyama(np.array([centre(r["cam_from_world"]) for r in reg]),
                  np.array([gt_centre[r["image_id"]] for r in reg]))  # fmt: skip
    scale = np.ptp(np.array(list(gt_centre.values())), axis=0).max()
    for r in ok:
        err = np.linalg.norm(apply_sim3(sim, centre(r["cam_from_world"])[None])[0]
                             - gt_centre[r["image_id"]])  # fmt: skip
        assert err < 0.03 * scale, (r["image_id"], err, scale)

    # ... and reach the exported model through the bundle adjustment
    ba = {
        r["image_id"]: r for r in pq.read_table(w / "bundle-adjust" / "cameras.parquet").to_pylist()
    }
    assert all(
        ba[r["image_id"]]["registered"] and ba[r["image_id"]]["observations"] > 0 for r in ok
    )
    fates = {r["image_id"]: r for r in pq.read_table(w / "export" / "images.parquet").to_pylist()}
    for r in rows:
        fate = fates[r["image_id"]]
        assert fate["registered"] == r["registered"]
        if not r["registered"]:
            assert "track could not register it" in fate["reason"]
    summary = json.loads((w / "track" / "manifest.json").read_text())["summary"]
    assert summary["localised_images"] == len(ok) and summary["unregistered_images"] == len(lost)


def test_localisation_can_be_turned_off(lossy: tuple[Path, Path], tmp_path: Path) -> None:
    import shutil

    import pyarrow.parquet as pq
    import yaml

    _data, w = lossy
    copy = tmp_path / "w"
    shutil.copytree(w, copy)
    config = yaml.safe_load((copy / "merg3r.yaml").read_text())
    config["track"] = {"localise": {"enabled": False}}
    (copy / "merg3r.yaml").write_text(yaml.safe_dump(config))
    assert cli("track", copy) == 0
    rows = pq.read_table(copy / "track" / "cameras.parquet").to_pylist()
    assert rows and not any(r["registered"] for r in rows)
    tried = [r for r in rows if r["reason"] != "no verified match with a registered image"]
    assert tried and all("track.localise.enabled" in r["reason"] for r in tried)
    lost = {r["image_id"] for r in rows}
    obs = pq.read_table(copy / "track" / "observations.parquet").column("image_id").to_pylist()
    assert not lost & set(obs)  # no observation of an unregistered image stays in a track


def test_lost_k_zero_pairs_no_lost_image(lossy: tuple[Path, Path], tmp_path: Path) -> None:
    """``match --lost-k 0``: the images align left out get no features and no pairs, so track
    registers none of them and says why."""
    import shutil

    import pyarrow.parquet as pq

    _data, w = lossy
    copy = tmp_path / "w"
    shutil.copytree(w, copy)
    assert cli("match", copy, "--lost-k", "0") == 0
    lost = {
        r["image_id"]
        for r in pq.read_table(copy / "align" / "cameras.parquet").to_pylist()
        if not r["registered"]
    }
    pairs = pq.read_table(copy / "match" / "pairs.parquet").to_pylist()
    assert lost and not any(p["image_a"] in lost or p["image_b"] in lost for p in pairs)
    summary = json.loads((copy / "match" / "manifest.json").read_text())["summary"]
    assert summary["unregistered_images"] == 0 and summary["unregistered_pairs"] == 0
    assert cli("track", copy) == 0
    rows = pq.read_table(copy / "track" / "cameras.parquet").to_pylist()
    assert {r["image_id"] for r in rows} == lost and not any(r["registered"] for r in rows)
    assert all(r["reason"] == "no verified match with a registered image" for r in rows)
