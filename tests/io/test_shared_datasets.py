"""Every dataset under ../shared/data loads, and its ground-truth poses agree with the images:
SIFT matches between neighbouring views (RANSAC-fundamental inliers) satisfy the epipolar
constraint of the ground-truth fundamental matrix to within a couple of pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.io.reference import load_reference

DATASETS = ("fox", "temple_ring", "fountain_p11", "lego_synthetic", "rgbd_5")
#: Longest image side used for SIFT (fox is 1920 px high); keeps the test fast.
MAX_SIDE = 960
PAIRS_PER_DATASET = 3


def _load_gray(path: Path, scale: float) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    if img.ndim == 3 and img.shape[2] == 4:  # RGBA: composite onto white
        alpha = img[:, :, 3:4].astype(np.float32) / 255.0
        img = (img[:, :, :3] * alpha + 255.0 * (1.0 - alpha)).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if scale != 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return img


def _neighbour_pairs(cams: CameraSet, count: int) -> list[tuple[int, int]]:
    """``count`` (base, neighbour) pairs: bases spread over the set, each with its nearest
    camera (by centre) whose optical axis is within 45 degrees."""
    centres = cams.centers()
    axes = cams.R[:, 2, :]
    pairs = []
    for i in np.linspace(0, len(cams) - 1, count).round().astype(int):
        d = np.linalg.norm(centres - centres[i], axis=1)
        ok = (axes @ axes[i] > np.cos(np.radians(45))) & (d > 0)
        d[~ok] = np.inf
        pairs.append((int(i), int(np.argmin(d))))
    return pairs


def _fundamental(cams: CameraSet, i: int, j: int) -> np.ndarray:
    """GT F with x_j^T F x_i = 0 (OpenCV pixel centres)."""
    R = cams.R[j] @ cams.R[i].T
    t = cams.t[j] - R @ cams.t[i]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(cams.K[j]).T @ tx @ R @ np.linalg.inv(cams.K[i])


def _sampson(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    h1 = np.column_stack([x1, np.ones(len(x1))])
    h2 = np.column_stack([x2, np.ones(len(x2))])
    Fx1 = h1 @ F.T
    Ftx2 = h2 @ F
    num = np.sum(h2 * Fx1, axis=1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.sqrt(num / den)


def _matched_points(root: Path, cams: CameraSet, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted ratio-test SIFT matches in full-resolution pixels (OpenCV centres)."""
    import cv2

    scale = min(1.0, MAX_SIDE / max(int(cams.width[i]), int(cams.height[i])))
    sift = cv2.SIFT_create(nfeatures=3000)
    pts = []
    feats = []
    for k in (i, j):
        img = _load_gray(root / "images" / cams.names[k], scale)
        kp, desc = sift.detectAndCompute(img, None)
        feats.append((kp, desc))
    (kp1, d1), (kp2, d2) = feats
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in (p for p in knn if len(p) == 2) if m.distance < 0.75 * n.distance]
    for k, kps, attr in ((i, kp1, "queryIdx"), (j, kp2, "trainIdx")):
        xy = np.array([kps[getattr(m, attr)].pt for m in good], np.float64).reshape(-1, 2)
        xy = (xy + 0.5) / scale - 0.5  # back to full-resolution OpenCV pixel centres
        if np.any(cams.distortion[k] != 0):
            xy = cv2.undistortPoints(
                xy.reshape(-1, 1, 2), cams.K[k], cams.distortion[k], P=cams.K[k]
            ).reshape(-1, 2)
        pts.append(xy)
    return pts[0], pts[1]


@pytest.mark.parametrize("name", DATASETS)
def test_dataset_loads_with_conventions(shared_data: Path, name: str) -> None:
    ref = load_reference(shared_data / name)
    cams = ref.cameras
    assert ref.source == "dataset"
    assert len(cams) == len(list((shared_data / name / "images").iterdir()))
    for k in range(len(cams)):
        assert (shared_data / name / "images" / cams.names[k]).is_file()
        np.testing.assert_allclose(cams.R[k] @ cams.R[k].T, np.eye(3), atol=1e-6)
        assert np.linalg.det(cams.R[k]) == pytest.approx(1.0, abs=1e-6)
        # Principal point inside the image (OpenCV centres).
        assert 0 < cams.K[k, 0, 2] < cams.width[k] and 0 < cams.K[k, 1, 2] < cams.height[k]
    if name == "fox":
        assert np.any(cams.distortion != 0)
    else:
        assert np.all(cams.distortion == 0)


@pytest.mark.parametrize("name", DATASETS)
def test_ground_truth_satisfies_epipolar_constraint(shared_data: Path, name: str) -> None:
    import cv2

    root = shared_data / name
    cams = load_reference(root).cameras
    medians = []
    for i, j in _neighbour_pairs(cams, PAIRS_PER_DATASET):
        x1, x2 = _matched_points(root, cams, i, j)
        if len(x1) < 30:
            medians.append(np.inf)
            continue
        _, mask = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, 2.0, 0.999)
        inl = mask.ravel().astype(bool)
        if inl.sum() < 20:
            medians.append(np.inf)
            continue
        medians.append(float(np.median(_sampson(_fundamental(cams, i, j), x1[inl], x2[inl]))))
    good = sum(m < 2.0 for m in medians)
    assert good >= len(medians) - 1 and good >= 2, f"{name}: median Sampson px per pair {medians}"
