"""SIFT finds matches between neighbouring synthetic frames that obey the true epipolar geometry."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.synth.dataset import cached_scene
from merg3r_flow.synth.render import render_view
from merg3r_flow.synth.trajectories import make_trajectory


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


@pytest.mark.parametrize(("name", "kind"), [("room", "orbit"), ("house", "walk")])
def test_sift_matches_agree_with_ground_truth_epipolar_geometry(name: str, kind: str) -> None:
    cv2 = pytest.importorskip("cv2")
    W, H = 256, 192
    f = (W / 2) / np.tan(np.deg2rad(60) / 2)
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    scene = cached_scene(name, 0, 256)
    cams = make_trajectory(scene, kind, 120, np.random.default_rng(0))
    i, j = 10, 12
    imgs = [
        cv2.cvtColor(render_view(scene, cams[k], K, W, H)[0], cv2.COLOR_RGB2GRAY) for k in (i, j)
    ]
    sift = cv2.SIFT_create()
    (k1, d1), (k2, d2) = (sift.detectAndCompute(im, None) for im in imgs)
    assert len(k1) > 100 and len(k2) > 100
    pairs = cv2.BFMatcher().knnMatch(d1, d2, k=2)
    good = [m for m, n in pairs if m.distance < 0.75 * n.distance]
    assert len(good) >= 40
    x1 = np.array([k1[m.queryIdx].pt for m in good])
    x2 = np.array([k2[m.trainIdx].pt for m in good])
    # relative pose cam_j_from_cam_i and the fundamental matrix in OpenCV pixel centres
    Ri, ti, Rj, tj = cams[i][:, :3], cams[i][:, 3], cams[j][:, :3], cams[j][:, 3]
    R = Rj @ Ri.T
    t = tj - R @ ti
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ _skew(t) @ R @ Kinv
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    l2 = h1 @ F.T
    dist = np.abs((h2 * l2).sum(1)) / np.linalg.norm(l2[:, :2], axis=1)
    assert np.mean(dist < 1.5) > 0.8
    assert np.median(dist) < 0.5
