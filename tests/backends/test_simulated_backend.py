"""The ``simulated`` backend: its errors match the noise it was configured with."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from merg3r_flow.backends.base import SubsetInput, SubsetPrediction, intrinsics_to_original
from merg3r_flow.backends.registry import create_backend
from merg3r_flow.backends.simulated import (
    Backend,
    Options,
    downsample_depth,
    gauge_from_info,
    smooth_field,
)
from merg3r_flow.errors import ConfigError, InputError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.geometry.rotations import relative_rotation_angle, rotation_angle, so3_exp
from merg3r_flow.geometry.sim3 import invert_sim3, transform_poses
from merg3r_flow.io.reference import load_reference

W, H, N_SCENE, N_DISTRACT = 96, 72, 60, 4

ZERO: dict[str, Any] = {
    "rotation_noise_deg": 0.0,
    "translation_noise": 0.0,
    "focal_error": 0.0,
    "depth_noise_lowfreq": 0.0,
    "depth_noise_pixel": 0.0,
    "outlier_rate": 0.0,
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny synthetic room: 60 scene frames and 4 distractors, 96 x 72."""
    from merg3r_flow.synth import SynthOptions, generate

    out = tmp_path_factory.mktemp("sim") / "room"
    options = SynthOptions(
        scene="room",
        num_frames=N_SCENE,
        width=W,
        height=H,
        texture_size=64,
        cloud_points=2000,
        seed=3,
        distractors=N_DISTRACT,
    )
    generate(options, out)
    return out


@pytest.fixture(scope="module")
def truth(dataset: Path) -> tuple[CameraSet, dict[str, np.ndarray], tuple[str, ...]]:
    import zarr

    ref = load_reference(dataset)
    group = zarr.open_group(str(dataset / "gt" / "depth.zarr"), mode="r")
    names = [str(n) for n in group.attrs["image_names"]]
    depth = np.asarray(group["depth"][:])
    return ref.cameras, dict(zip(names, depth, strict=True)), ref.distractors


def subset_of(dataset: Path, subset_id: int = 0, root: Path | None = None) -> SubsetInput:
    root = dataset / "images" if root is None else root
    names = sorted(p.relative_to(root).as_posix() for p in (dataset / "images").iterdir())
    return SubsetInput(
        subset_id=subset_id,
        image_ids=np.arange(100, 100 + len(names)),
        paths=tuple(root / n for n in names),
        sizes=np.tile([W, H], (len(names), 1)),
        names=tuple(names),
        dataset_root=root,
    )


def predict(subset: SubsetInput, **options: Any) -> SubsetPrediction:
    pred = create_backend("simulated", options).predict(subset)
    pred.validate(len(subset))
    return pred


def world_poses(pred: SubsetPrediction) -> np.ndarray:
    """[T, 3, 4] predicted poses moved back from the subset gauge to the true world."""
    return transform_poses(pred.cam_from_world, invert_sim3(gauge_from_info(pred.info)))


def scene_rows(subset: SubsetInput, cameras: CameraSet) -> tuple[np.ndarray, np.ndarray]:
    """Indices in the subset of the scene frames and their rows in ``cameras``."""
    idx = cameras.index()
    keep = [i for i, n in enumerate(subset.names) if Path(n).name in idx]
    return np.array(keep), np.array([idx[Path(subset.names[i]).name] for i in keep])


def centres(poses: np.ndarray) -> np.ndarray:
    return -np.einsum("nji,nj->ni", poses[:, :, :3], poses[:, :, 3])


# --------------------------------------------------------------------------------------------


def test_zero_noise_returns_the_truth_in_a_gauge(dataset: Path, truth: Any) -> None:
    cameras, depths, _ = truth
    subset = subset_of(dataset, subset_id=5)
    pred = predict(subset, **ZERO)
    keep, rows = scene_rows(subset, cameras)
    assert pred.registered.sum() == N_SCENE and np.all(pred.registered[keep])
    s = gauge_from_info(pred.info)[0]
    assert 0.2 <= s <= 5.0 and abs(s - 1.0) > 1e-3  # a real gauge, not the identity
    # in the gauge the poses differ from the truth; undone, they equal it
    assert np.abs(pred.cam_from_world[keep] - cameras.cam_from_world[rows]).max() > 0.1
    np.testing.assert_allclose(world_poses(pred)[keep], cameras.cam_from_world[rows], atol=1e-6)
    K0 = intrinsics_to_original(pred.K[keep], pred.pred_from_orig[keep])
    np.testing.assert_allclose(K0, cameras.K[rows], atol=1e-9)
    assert pred.depth.shape == (len(subset), H, W)
    for i, r in zip(keep, rows, strict=True):
        gt = depths[cameras.names[r]]
        np.testing.assert_allclose(pred.depth[i] / s, gt, rtol=2e-6, atol=0)
        assert np.array_equal(pred.confidence[i] > 0, gt > 0)
    assert pred.model == "simulated" and pred.version


def test_identity_gauge_option(dataset: Path, truth: Any) -> None:
    cameras, _, _ = truth
    subset = subset_of(dataset)
    pred = predict(subset, random_gauge=False, **ZERO)
    keep, rows = scene_rows(subset, cameras)
    np.testing.assert_allclose(pred.cam_from_world[keep], cameras.cam_from_world[rows], atol=1e-12)
    assert pred.info["gauge_scale"] == 1.0


def test_downsampled_prediction_maps_exactly_to_the_original(dataset: Path, truth: Any) -> None:
    """Factor 3 (odd): each prediction pixel is centred on original pixel (3u + 1, 3v + 1)."""
    cameras, depths, _ = truth
    subset = subset_of(dataset)
    pred = predict(subset, depth_max_side=32, **ZERO)
    assert pred.depth.shape == (len(subset), H // 3, W // 3)
    keep, rows = scene_rows(subset, cameras)
    A = pred.pred_from_orig[keep[0]]
    np.testing.assert_allclose(A @ [3 * 5 + 1, 3 * 7 + 1, 1], [5, 7], atol=1e-12)
    np.testing.assert_allclose(
        intrinsics_to_original(pred.K[keep], pred.pred_from_orig[keep]), cameras.K[rows], atol=1e-9
    )
    s = gauge_from_info(pred.info)[0]
    rel = []
    for i, r in zip(keep, rows, strict=True):
        centre = depths[cameras.names[r]][1::3, 1::3]
        ok = (pred.depth[i] > 0) & (centre > 0)
        rel.append(np.abs(pred.depth[i][ok] / s / centre[ok] - 1.0))
    rel_all = np.concatenate(rel)
    # planar interiors are exact; blocks straddling a depth edge mix surfaces
    assert np.median(rel_all) < 1e-5 and np.mean(rel_all < 1e-5) > 0.6


def test_downsample_depth_is_exact_on_a_plane() -> None:
    ys, xs = np.mgrid[0:12, 0:16].astype(np.float64)
    plane = lambda x, y: 1.0 / (0.01 * x + 0.02 * y + 0.5)  # noqa: E731  (1/z linear in pixels)
    depth = plane(xs, ys).astype(np.float32)
    depth[0, 0] = 0.0  # a hole empties its whole block
    out = downsample_depth(depth, 4)
    assert out.shape == (3, 4) and out[0, 0] == 0.0
    v, u = np.mgrid[0:3, 0:4]
    expected = plane(4 * u + 1.5, 4 * v + 1.5)
    np.testing.assert_allclose(out.ravel()[1:], expected.ravel()[1:], rtol=1e-6)


def test_rotation_and_translation_noise_match_configuration(dataset: Path, truth: Any) -> None:
    cameras, _, _ = truth
    angles, dists = [], []
    for sid in (0, 1, 2):
        subset = subset_of(dataset, subset_id=sid)
        pred = predict(subset, **{**ZERO, "rotation_noise_deg": 2.0, "translation_noise": 0.03})
        keep, rows = scene_rows(subset, cameras)
        P = world_poses(pred)[keep]
        angles.append(np.degrees(relative_rotation_angle(P[:, :, :3], cameras.R[rows])))
        dists.append(np.linalg.norm(centres(P) - cameras.centers()[rows], axis=1))
        scale = float(pred.info["scene_scale"])
    rms_angle = float(np.sqrt(np.mean(np.concatenate(angles) ** 2)))
    rms_dist = float(np.sqrt(np.mean(np.concatenate(dists) ** 2))) / scale
    assert 2.0 * 0.7 < rms_angle < 2.0 * 1.3
    assert 0.03 * 0.7 < rms_dist < 0.03 * 1.3
    c = cameras.centers()
    expected_scale = np.median(np.linalg.norm(c - np.median(c, axis=0), axis=1))
    assert scale == pytest.approx(expected_scale)


def test_focal_error_matches_configuration(dataset: Path, truth: Any) -> None:
    cameras, _, _ = truth
    logs = []
    for sid in (0, 1, 2):
        subset = subset_of(dataset, subset_id=sid)
        pred = predict(subset, **{**ZERO, "focal_error": 0.05})
        keep, rows = scene_rows(subset, cameras)
        K0 = intrinsics_to_original(pred.K[keep], pred.pred_from_orig[keep])
        fx, fy = K0[:, 0, 0] / cameras.K[rows, 0, 0], K0[:, 1, 1] / cameras.K[rows, 1, 1]
        np.testing.assert_allclose(fx, fy, rtol=1e-12)
        np.testing.assert_allclose(K0[:, :2, 2], cameras.K[rows, :2, 2], atol=1e-9)
        logs.append(np.log(fx))
        # a focal error alone leaves the poses exact
        np.testing.assert_allclose(world_poses(pred)[keep], cameras.cam_from_world[rows], atol=1e-6)
    std = float(np.sqrt(np.mean(np.concatenate(logs) ** 2)))
    assert 0.05 * 0.7 < std < 0.05 * 1.3


def _log_ratio(pred: SubsetPrediction, subset: SubsetInput, truth: Any) -> list[np.ndarray]:
    """Per scene frame, [H, W] log(pred depth / (gauge scale * true depth)); NaN without depth."""
    cameras, depths, _ = truth
    s = gauge_from_info(pred.info)[0]
    keep, rows = scene_rows(subset, cameras)
    out = []
    for i, r in zip(keep, rows, strict=True):
        gt = depths[cameras.names[r]]
        assert np.array_equal(pred.depth[i] > 0, gt > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            out.append(np.where(gt > 0, np.log(pred.depth[i] / (s * gt)), np.nan))
    return out


def test_low_frequency_depth_noise(dataset: Path, truth: Any) -> None:
    subset = subset_of(dataset)
    pred = predict(subset, **{**ZERO, "depth_noise_lowfreq": 0.05})
    for lr in _log_ratio(pred, subset, truth):
        valid = np.isfinite(lr)
        assert np.sqrt(np.mean(lr[valid] ** 2)) == pytest.approx(0.05, rel=1e-4)
        step = lr[:, 1:] - lr[:, :-1]
        assert np.nanstd(step) < 0.1 * 0.05  # smooth: neighbours nearly equal


def test_per_pixel_depth_noise(dataset: Path, truth: Any) -> None:
    subset = subset_of(dataset)
    pred = predict(subset, **{**ZERO, "depth_noise_pixel": 0.04})
    lr = np.stack(_log_ratio(pred, subset, truth))
    assert np.nanstd(lr) == pytest.approx(0.04, rel=0.05)
    assert abs(np.nanmean(lr)) < 0.002
    a, b = lr[:, :, 1:].ravel(), lr[:, :, :-1].ravel()
    ok = np.isfinite(a) & np.isfinite(b)
    assert abs(np.corrcoef(a[ok], b[ok])[0, 1]) < 0.05  # independent per pixel


def test_confidence_decreases_with_injected_depth_error(dataset: Path, truth: Any) -> None:
    from scipy.stats import spearmanr

    subset = subset_of(dataset)
    pred = predict(
        subset,
        **{**ZERO, "depth_noise_pixel": 0.05, "depth_noise_lowfreq": 0.03, "confidence_sigma": 0.1},
    )
    keep, _ = scene_rows(subset, truth[0])
    lr = _log_ratio(pred, subset, truth)
    err = np.concatenate([np.abs(np.exp(x[np.isfinite(x)]) - 1.0) for x in lr])
    conf = np.concatenate(
        [pred.confidence[i][np.isfinite(x)] for i, x in zip(keep, lr, strict=True)]
    )
    assert spearmanr(err, conf).statistic < -0.99
    # without pose error the frame factor is 1: confidence is exactly exp(-|r| / sigma)
    np.testing.assert_allclose(conf, np.exp(-err / 0.1), rtol=1e-4, atol=1e-6)
    assert np.all(pred.confidence[~pred.registered] == 0)


def test_confidence_decreases_with_pose_error(dataset: Path, truth: Any) -> None:
    from scipy.stats import spearmanr

    cameras, _, _ = truth
    subset = subset_of(dataset)
    pred = predict(subset, **{**ZERO, "rotation_noise_deg": 3.0, "translation_noise": 0.02})
    keep, rows = scene_rows(subset, cameras)
    P = world_poses(pred)[keep]
    angle = np.degrees(relative_rotation_angle(P[:, :, :3], cameras.R[rows]))
    dist = np.linalg.norm(centres(P) - cameras.centers()[rows], axis=1) / pred.info["scene_scale"]
    frame_conf = np.array([pred.confidence[i][pred.confidence[i] > 0].max() for i in keep])
    assert spearmanr(angle / 5.0 + dist / 0.05, frame_conf).statistic < -0.99
    np.testing.assert_allclose(frame_conf, np.exp(-angle / 5.0 - dist / 0.05), rtol=1e-5)


def test_outliers_are_wildly_wrong_and_low_confidence(dataset: Path, truth: Any) -> None:
    cameras, _, _ = truth
    wrong_all, conf_out, conf_in, listed = [], [], [], 0
    for sid in (0, 1, 2):
        subset = subset_of(dataset, subset_id=sid)
        pred = predict(subset, **{**ZERO, "rotation_noise_deg": 0.5, "outlier_rate": 0.3})
        keep, rows = scene_rows(subset, cameras)
        P = world_poses(pred)[keep]
        angle = np.degrees(relative_rotation_angle(P[:, :, :3], cameras.R[rows]))
        dist = np.linalg.norm(centres(P) - cameras.centers()[rows], axis=1)
        wrong = (angle > 10.0) | (dist > 0.3 * float(pred.info["scene_scale"]))
        ids = set(json.loads(str(pred.info["outlier_image_ids"])))
        assert ids == {int(subset.image_ids[i]) for i in keep[wrong]}
        assert pred.info["outliers"] == int(wrong.sum())
        assert np.all(dist[wrong] >= 0.5 * float(pred.info["scene_scale"]) - 1e-9)
        assert np.all(angle[~wrong] < 3.0)
        listed += len(ids)
        wrong_all.append(wrong)
        mean_conf = np.array([pred.confidence[i][pred.depth[i] > 0].mean() for i in keep])
        conf_out.append(mean_conf[wrong])
        conf_in.append(mean_conf[~wrong])
    rate = float(np.concatenate(wrong_all).mean())
    assert 0.3 - 0.13 < rate < 0.3 + 0.13
    assert np.concatenate(conf_out).max() < 0.1 * np.concatenate(conf_in).min()


def test_distractors_are_unregistered(dataset: Path, truth: Any) -> None:
    _, _, distractors = truth
    assert len(distractors) == N_DISTRACT
    subset = subset_of(dataset)
    pred = predict(subset)
    out = np.array([n in distractors for n in subset.names])
    assert np.array_equal(~pred.registered, out)
    assert np.all(pred.depth[out] == 0) and np.all(pred.confidence[out] == 0)
    assert np.all(np.isnan(pred.cam_from_world[out])) and np.all(np.isnan(pred.K[out]))
    assert pred.info["registered"] == N_SCENE


def test_deterministic_per_seed_subset_and_images(dataset: Path) -> None:
    subset = subset_of(dataset, subset_id=4)
    a, b = predict(subset, seed=7), predict(subset, seed=7)
    for key in ("cam_from_world", "K", "depth", "confidence", "registered"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert a.info == b.info
    other_seed = predict(subset, seed=8)
    other_subset = predict(subset_of(dataset, subset_id=5), seed=7)
    assert not np.array_equal(a.depth, other_seed.depth)
    assert not np.array_equal(a.depth, other_subset.depth)
    # one frame's errors depend on (seed, subset, image id), not on the other frames
    part = SubsetInput(
        subset_id=4,
        image_ids=subset.image_ids[10:20],
        paths=subset.paths[10:20],
        sizes=subset.sizes[10:20],
        names=subset.names[10:20],
        dataset_root=subset.dataset_root,
    )
    c = predict(part, seed=7)
    np.testing.assert_array_equal(c.K, a.K[10:20])
    np.testing.assert_array_equal(c.confidence, a.confidence[10:20])
    ga, gc = gauge_from_info(a.info), gauge_from_info(c.info)
    np.testing.assert_allclose(c.depth / gc[0] * ga[0], a.depth[10:20], rtol=1e-5)


def test_gauges_differ_between_subsets_and_stay_in_range(dataset: Path) -> None:
    scales = []
    for sid in range(6):
        pred = predict(subset_of(dataset, subset_id=sid), **ZERO)
        s, R, _ = gauge_from_info(pred.info)
        assert 0.2 <= s <= 5.0
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        scales.append(s)
    assert len(set(scales)) == 6


def test_refuses_data_without_ground_truth(tmp_path: Path, dataset: Path) -> None:
    images = tmp_path / "photos" / "images"
    images.mkdir(parents=True)
    shutil.copy(next((dataset / "images").iterdir()), images / "a.png")
    subset = SubsetInput(
        subset_id=0,
        image_ids=np.array([0]),
        paths=(images / "a.png",),
        sizes=np.array([[W, H]]),
        names=("a.png",),
        dataset_root=images,
    )
    with pytest.raises(InputError, match=r"photos.*merg3r synth"):
        predict(subset)
    with pytest.raises(InputError, match=r"nowhere.*merg3r synth"):
        predict(subset, reference=str(tmp_path / "nowhere"))
    # the right reference given explicitly, but an image it does not know
    with pytest.raises(InputError, match=r"'a.png' is not in its ground truth"):
        predict(subset, reference=str(dataset))


def test_explicit_reference_and_catalogue_at_dataset_root(dataset: Path) -> None:
    base = predict(subset_of(dataset), **ZERO)
    # catalogued from the dataset root: names are images/<name>, ground truth in the same folder
    at_root = predict(subset_of(dataset, root=dataset), **ZERO)
    np.testing.assert_array_equal(at_root.cam_from_world, base.cam_from_world)
    explicit = predict(subset_of(dataset), reference=str(dataset), **ZERO)
    np.testing.assert_array_equal(explicit.depth, base.depth)


def test_size_mismatch_is_refused(dataset: Path) -> None:
    subset = subset_of(dataset)
    bad = SubsetInput(
        subset_id=0,
        image_ids=subset.image_ids,
        paths=subset.paths,
        sizes=np.tile([W * 2, H * 2], (len(subset), 1)),
        names=subset.names,
        dataset_root=subset.dataset_root,
    )
    with pytest.raises(InputError, match="ground truth is 96x72"):
        predict(bad)


def test_options_are_validated() -> None:
    with pytest.raises(ConfigError, match="bogus"):
        create_backend("simulated", {"bogus": 1})
    with pytest.raises(ConfigError, match="gauge_scale_min"):
        create_backend("simulated", {"gauge_scale_min": 3.0, "gauge_scale_max": 2.0})
    backend = create_backend("simulated", {"seed": 2})
    assert isinstance(backend, Backend) and backend.name == "simulated"
    for name, field in Options.model_fields.items():
        assert field.description, name


def test_helpers() -> None:
    w = np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0], [1e-9, 0.0, 0.0]])
    R = so3_exp(w)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(rotation_angle(R), np.linalg.norm(w, axis=1), atol=1e-12)
    np.testing.assert_allclose(R[0] @ w[0], w[0], atol=1e-12)  # the axis is fixed
    nodes = np.arange(9.0).reshape(3, 3)
    field = smooth_field(nodes, 5, 9)
    assert field.shape == (5, 9)
    assert field[0, 0] == 0.0 and field[-1, -1] == 8.0 and field[2, 4] == 4.0


def test_a_folded_subset_turns_its_last_frames_together(dataset: Path, truth: Any) -> None:
    from merg3r_flow.geometry.rotations import relative_rotation_angle

    cameras, _, _ = truth
    subset = subset_of(dataset, subset_id=3)
    keep, rows = scene_rows(subset, cameras)
    plain = predict(subset, random_gauge=False, **ZERO)
    folded = predict(
        subset, random_gauge=False, fold_subsets=[3], fold_fraction=0.5, fold_deg=90.0, **ZERO
    )
    ids = json.loads(folded.info["folded_image_ids"])
    T = len(subset)
    last_half = set(range(T - -(-T // 2), T))
    assert ids == [int(subset.image_ids[k]) for k in keep if k in last_half]  # scene frames
    turned = np.isin(subset.image_ids, ids)
    angle = np.degrees(relative_rotation_angle(
        folded.cam_from_world[keep][:, :, :3], cameras.cam_from_world[rows][:, :, :3]
    ))  # fmt: skip
    np.testing.assert_allclose(angle[turned[keep]], 90.0, atol=1e-6)
    np.testing.assert_allclose(angle[~turned[keep]], 0.0, atol=1e-6)
    np.testing.assert_array_equal(folded.depth, plain.depth)  # consistent in itself
    # another subset is not folded
    other = predict(subset_of(dataset, subset_id=4), fold_subsets=[3], **ZERO)
    assert json.loads(other.info["folded_image_ids"]) == []
