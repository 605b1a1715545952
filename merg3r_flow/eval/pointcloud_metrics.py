"""Point-cloud metrics (accuracy, completion, normal consistency), PCA normals and ICP.

Protocol (Spann3R / CUT3R / Pi3 / TTT3R, re-implemented with scipy's KD-tree):

- Accuracy: distances from each predicted point to its nearest reference point; mean and
  median.
- Completion: distances from each reference point to its nearest predicted point; mean and
  median.
- Normal consistency: ``|n_pred . n_ref|`` between a point's normal and its nearest neighbour's,
  in both directions (prediction -> reference and reference -> prediction); reported as the
  average of the two directions' means (and of their medians). Normals are unit vectors; when a
  cloud has none they are estimated by PCA over its ``k`` nearest neighbours (the baselines use
  Open3D's ``estimate_normals``, the same local-plane fit).
- The prediction is first moved into the reference frame by the camera Sim(3) alignment; an
  optional point-to-point ICP (rigid, correspondences closer than a distance threshold) refines
  it, as the baselines' ``registration_icp`` does.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict

from merg3r_flow.geometry.sim3 import Sim3, apply_sim3, compose_sim3, identity_sim3, umeyama


class PointCloudMetrics(BaseModel):
    """Distances in reference units; normal consistency in [0, 1] (``None`` without normals)."""

    model_config = ConfigDict(extra="forbid")

    accuracy_mean: float
    accuracy_median: float
    completion_mean: float
    completion_median: float
    normal_consistency_mean: float | None
    normal_consistency_median: float | None
    num_predicted_points: int
    num_reference_points: int


def estimate_normals(xyz: np.ndarray, k: int = 30) -> np.ndarray:
    """Unit normals [P, 3] of points ``xyz`` [P, 3]: the smallest-eigenvalue eigenvector of
    the covariance of each point's ``k`` nearest neighbours (itself included). Their sign is
    arbitrary (the metrics use ``|dot|``)."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64)
    p = xyz.shape[0]
    if p < 3:
        raise ValueError(f"estimate_normals: need at least 3 points, got {p}")
    k = min(k, p)
    _, idx = cKDTree(xyz).query(xyz, k=k)
    normals = np.empty_like(xyz)
    chunk = 65536
    for start in range(0, p, chunk):
        nb = xyz[idx[start : start + chunk]]  # [C, k, 3]
        centred = nb - nb.mean(axis=1, keepdims=True)
        cov = np.einsum("cki,ckj->cij", centred, centred)
        _, vecs = np.linalg.eigh(cov)
        normals[start : start + chunk] = vecs[:, :, 0]
    return normals


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def pointcloud_metrics(
    pred_xyz: np.ndarray,
    ref_xyz: np.ndarray,
    pred_normals: np.ndarray | None = None,
    ref_normals: np.ndarray | None = None,
) -> PointCloudMetrics:
    """Accuracy, completion and normal consistency of ``pred_xyz`` [P, 3] against
    ``ref_xyz`` [Q, 3], both in the reference frame. Normal consistency is computed only when
    both normal arrays ([P, 3], [Q, 3]) are given."""
    from scipy.spatial import cKDTree

    pred = np.asarray(pred_xyz, np.float64)
    ref = np.asarray(ref_xyz, np.float64)
    if pred.shape[0] == 0 or ref.shape[0] == 0:
        raise ValueError("pointcloud_metrics: both clouds need at least one point")
    d_acc, i_acc = cKDTree(ref).query(pred)
    d_comp, i_comp = cKDTree(pred).query(ref)
    nc_mean = nc_median = None
    if pred_normals is not None and ref_normals is not None:
        npred = _unit(np.asarray(pred_normals, np.float64))
        nref = _unit(np.asarray(ref_normals, np.float64))
        nc_acc = np.abs(np.sum(npred * nref[i_acc], axis=1))
        nc_comp = np.abs(np.sum(nref * npred[i_comp], axis=1))
        nc_mean = float((nc_acc.mean() + nc_comp.mean()) / 2.0)
        nc_median = float((np.median(nc_acc) + np.median(nc_comp)) / 2.0)
    return PointCloudMetrics(
        accuracy_mean=float(d_acc.mean()),
        accuracy_median=float(np.median(d_acc)),
        completion_mean=float(d_comp.mean()),
        completion_median=float(np.median(d_comp)),
        normal_consistency_mean=nc_mean,
        normal_consistency_median=nc_median,
        num_predicted_points=int(pred.shape[0]),
        num_reference_points=int(ref.shape[0]),
    )


def icp_point_to_point(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    max_distance: float,
    max_iterations: int = 50,
    tolerance: float = 1e-9,
    with_scale: bool = False,
) -> Sim3:
    """Rigid (optionally similarity) point-to-point ICP aligning ``src`` [P, 3] onto
    ``dst`` [Q, 3].

    Each iteration pairs every moved source point with its nearest destination point, keeps
    pairs closer than ``max_distance`` and refits with Umeyama; stops when the RMSE of the kept
    pairs changes by less than ``tolerance`` (relative) or after ``max_iterations``.

    Returns:
        ``(s, R, t)`` with ``dst ≈ s R src + t`` (the identity when fewer than 3 pairs are
        ever within ``max_distance``).
    """
    from scipy.spatial import cKDTree

    src = np.asarray(src, np.float64)
    tree = cKDTree(np.asarray(dst, np.float64))
    dst = tree.data
    sim = identity_sim3()
    prev = np.inf
    for _ in range(max_iterations):
        moved = apply_sim3(sim, src)
        d, idx = tree.query(moved, distance_upper_bound=max_distance)
        keep = np.isfinite(d)
        if np.count_nonzero(keep) < 3:
            break
        rmse = float(np.sqrt(np.mean(d[keep] ** 2)))
        step = umeyama(moved[keep], dst[idx[keep]], with_scale=with_scale)
        sim = compose_sim3(step, sim)
        if abs(prev - rmse) <= tolerance * max(rmse, 1e-300):
            break
        prev = rmse
    return sim
