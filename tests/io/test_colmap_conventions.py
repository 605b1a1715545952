"""Convention test: a synthetic scene projected through the exported COLMAP models (the
reference writer :func:`write_colmap_model` and the export stage's :func:`build_model`),
reloaded from disk and projected by pycolmap, lands at the OpenCV projection + 0.5."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from merg3r_flow.bundle.projection import project
from merg3r_flow.export.colmap_model import build_model, write_model
from merg3r_flow.export.inputs import (
    BundleAdjusted,
    KeptObservations,
    RefinedCameras,
    RefinedPoints,
)
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.io.colmap import colmap_project, read_colmap_model, write_colmap_model

N, P = 5, 40


def scene(seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cam_from_world [N, 3, 4] looking at the origin, K [N, 3, 3] OpenCV, points [P, 3])."""
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(N):
        R = Rotation.from_euler("y", 20.0 * i - 40.0, degrees=True).as_matrix()
        poses.append(np.concatenate([R, [[0.1 * i], [-0.05], [4.0]]], axis=1))
    K = np.array([[[400.0 + 7 * i, 0, 319.5 - i], [0, 404.0 + 3 * i, 239.5 + 2 * i], [0, 0, 1]]
                  for i in range(N)])  # fmt: skip
    return np.stack(poses), K, rng.uniform(-1.0, 1.0, (P, 3))


def opencv_pixels(pose: np.ndarray, K: np.ndarray, dist: np.ndarray, X: np.ndarray) -> np.ndarray:
    import cv2

    rvec, _ = cv2.Rodrigues(pose[:, :3])
    uv, _ = cv2.projectPoints(X, rvec, pose[:, 3], K, dist)
    return uv.reshape(-1, 2)


@pytest.mark.parametrize("binary", [False, True])
def test_written_model_projects_at_opencv_plus_half(tmp_path: Path, binary: bool) -> None:
    poses, K, X = scene()
    dist = np.zeros((N, 4))
    dist[1] = [0.05, -0.02, 0.001, -0.0015]
    dist[3] = [-0.03, 0.0, 0.0, 0.0]
    cams = CameraSet([f"{i}.png" for i in range(N)], poses, K, [640] * N, [480] * N, dist)
    write_colmap_model(tmp_path, cams, binary=binary, points=X)
    import pycolmap

    rec = pycolmap.Reconstruction(str(tmp_path))
    for i in range(N):
        theirs = colmap_project(rec, cams.names[i], X)
        ours = opencv_pixels(poses[i], K[i], dist[i], X)
        np.testing.assert_allclose(theirs - ours, 0.5, rtol=0, atol=1e-7)
    back, _ = read_colmap_model(tmp_path)  # and the reader undoes it
    np.testing.assert_allclose(back.K, K, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(back.distortion, dist)


@pytest.mark.parametrize("camera_model", ["auto", "PINHOLE", "SIMPLE_RADIAL"])
def test_exported_model_projects_at_opencv_plus_half(tmp_path: Path, camera_model: str) -> None:
    import pycolmap

    poses, K, X = scene(5)
    K[:, 1, 1] = K[:, 0, 0]  # single-focal models need fx == fy
    k1 = np.zeros(N) if camera_model == "PINHOLE" else np.linspace(-0.04, 0.04, N)
    models = tuple("PINHOLE" if camera_model == "PINHOLE" else "SIMPLE_RADIAL" for _ in range(N))
    # observations: every point in every image, at its (distorted) OpenCV projection
    xy = np.concatenate([
        project((X @ poses[i, :, :3].T) + poses[i, :, 3], K[i], k1[i])[0] for i in range(N)
    ])  # fmt: skip
    image_ids = np.arange(N) * 3 + 1
    cameras = RefinedCameras(
        image_ids=image_ids, cam_from_world=poses, K=K, k1=k1, model=models,
        camera_id=np.full(N, -1), width=np.full(N, 640), height=np.full(N, 480), unregistered=0,
    )  # fmt: skip
    obs = KeptObservations(
        track_id=np.tile(np.arange(P), N), image_id=np.repeat(image_ids, P),
        keypoint_id=np.tile(np.arange(P), N), xy=xy, error_after=np.zeros(N * P, np.float32),
        total=N * P,
    )  # fmt: skip
    points = RefinedPoints(
        track_id=np.arange(P), xyz=X, rgb=np.full((P, 3), 90, np.uint8),
        confidence=np.ones(P, np.float32), mean_error=np.zeros(P, np.float32),
    )  # fmt: skip
    names = {int(i): f"img{int(i)}.jpg" for i in image_ids}
    rec, _ = build_model(BundleAdjusted(cameras, points, obs), names, camera_model=camera_model)
    rec = pycolmap.Reconstruction(str(write_model(rec, tmp_path / "sparse")))
    for n, image_id in enumerate(image_ids.tolist()):
        theirs = colmap_project(rec, names[image_id], X)
        ours = xy[n * P : (n + 1) * P]
        np.testing.assert_allclose(theirs - ours, 0.5, rtol=0, atol=1e-7)
        # the written 2D points are the observations + 0.5 too
        image = rec.find_image_with_name(names[image_id])
        points2d = np.array([p.xy for p in image.points2D])
        np.testing.assert_allclose(points2d - ours, 0.5, rtol=0, atol=1e-9)
