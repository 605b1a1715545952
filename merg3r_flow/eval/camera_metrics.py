"""Camera-pose metrics: pairwise relative-pose accuracy (RRA/RTA/AUC) and trajectory errors
(ATE/RRE/RTE) after a Sim(3) Umeyama alignment.

Protocols (what the baselines' evaluation code computes, re-implemented here):

Relative pose (DUSt3R / PoseDiffusion / VGGT CO3D protocol). For every unordered pair
``i < j`` of reference images (:func:`merg3r_flow.eval.evaluate.evaluate` orders them by name,
so no metric depends on the order of a model's files) the relative pose is
``cam_i_from_cam_j = T_i T_j^-1`` with ``T = cam_from_world``: rotation ``R_ij = R_i R_j^T``
and translation
``t_ij = t_i - R_ij t_j`` (camera j's centre seen from camera i), for the reference and the
prediction alike. The rotation error is the geodesic angle between the two ``R_ij``; the
translation error is the angle between the two ``t_ij`` directions, by default sign-free
(``min(a, 180 - a)``, VGGT's ``ambiguity=True``), a zero vector giving 90 degrees. A pair with
an image the reconstruction did not register gets infinite errors (a failure).
``RRA@t`` / ``RTA@t`` = percentage of all pairs whose rotation / translation error is ``< t``
degrees. ``AUC@T`` = mean over thresholds ``1..T`` degrees of the percentage of pairs with
``max(rot_err, trans_err) < t`` (the last threshold inclusive, as ``np.histogram`` bins it):
VGGT's ``calculate_auc_np`` times 100.

Trajectory (MASt3R-SfM / MonST3R / CUT3R protocol through evo). The predicted camera centres of
the registered images are aligned to the reference centres with a Sim(3) Umeyama fit
(``evo ... --align --correct_scale``); poses are then compared as camera-to-world SE(3)
matrices. ``ATE`` = RMSE of the aligned centre distances (evo APE, translation part).
``RTE`` / ``RRE`` = RMSE of the translation norm / rotation angle (degrees) of
``(P_i^-1 P_{i+1})^-1 (Q_i^-1 Q_{i+1})`` over consecutive registered images in video order
(name order when unknown), with ``P`` reference and ``Q`` aligned prediction
camera-to-world (evo RPE, delta 1 frame). Units: ATE and RTE in reference world units.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict

from merg3r_flow.geometry.rotations import angle_between_vectors, relative_rotation_angle
from merg3r_flow.geometry.sim3 import Sim3, umeyama


def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """All unordered pairs ``i < j`` of ``n`` items, as two [n(n-1)/2] int arrays (row-major)."""
    i, j = np.triu_indices(n, k=1)
    return i.astype(np.int64), j.astype(np.int64)


def relative_poses(
    cam_from_world: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``cam_i_from_cam_j`` for pairs ``(i, j)``: rotations [M, 3, 3] and translations [M, 3]."""
    R = cam_from_world[:, :, :3]
    t = cam_from_world[:, :, 3]
    R_ij = R[i] @ np.swapaxes(R[j], -1, -2)
    t_ij = t[i] - np.einsum("mab,mb->ma", R_ij, t[j])
    return R_ij, t_ij


def pairwise_pose_errors(
    ref_cam_from_world: np.ndarray,
    pred_cam_from_world: np.ndarray,
    registered: np.ndarray | None = None,
    *,
    translation_ambiguity: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Relative rotation and translation-direction errors over all pairs ``i < j``.

    Args:
        ref_cam_from_world: [N, 3, 4] reference poses.
        pred_cam_from_world: [N, 3, 4] predicted poses of the same images (rows of
            unregistered images are ignored).
        registered: [N] bool, which images the prediction registered (all when ``None``).
        translation_ambiguity: ignore the sign of the relative translation.

    Returns:
        ``(rot_err_deg, trans_err_deg)``, each [N(N-1)/2] in pair order of
        :func:`pair_indices`; ``inf`` for pairs with an unregistered image.
    """
    n = ref_cam_from_world.shape[0]
    reg = np.ones(n, bool) if registered is None else np.asarray(registered, bool)
    i, j = pair_indices(n)
    R_ref, t_ref = relative_poses(np.asarray(ref_cam_from_world, np.float64), i, j)
    pred = np.where(reg[:, None, None], pred_cam_from_world, ref_cam_from_world)
    R_pred, t_pred = relative_poses(np.asarray(pred, np.float64), i, j)
    rot = np.degrees(relative_rotation_angle(R_ref, R_pred))
    trans = np.degrees(angle_between_vectors(t_ref, t_pred, undirected=translation_ambiguity))
    ok = reg[i] & reg[j]
    return np.where(ok, rot, np.inf), np.where(ok, trans, np.inf)


def accuracy_under(errors: np.ndarray, threshold: float) -> float:
    """Percentage (0..100) of ``errors`` strictly below ``threshold``; 0 for no errors."""
    errors = np.asarray(errors, np.float64)
    if errors.size == 0:
        return 0.0
    return float(100.0 * np.mean(errors < threshold))


def pose_auc(rot_err: np.ndarray, trans_err: np.ndarray, max_threshold: int = 30) -> float:
    """AUC@max_threshold in percent: mean over ``t = 1..max_threshold`` degrees of the
    percentage of pairs with ``max(rot_err, trans_err) < t`` (``<=`` for the last ``t``)."""
    err = np.maximum(np.asarray(rot_err, np.float64), np.asarray(trans_err, np.float64))
    if err.size == 0:
        return 0.0
    thresholds = np.arange(1, max_threshold + 1, dtype=np.float64)
    below = err[None, :] < thresholds[:, None]
    below[-1] = err <= thresholds[-1]
    return float(100.0 * below.mean(axis=1).mean())


class TrajectoryErrors(BaseModel):
    """ATE / RTE / RRE after Sim(3) alignment (see the module docstring).

    ``ate``/``rte`` in reference world units, ``rre`` in degrees; ``sim3_scale`` is the fitted
    scale (reference units per predicted unit).
    """

    model_config = ConfigDict(extra="forbid")

    ate: float
    ate_mean: float
    ate_median: float
    rte: float
    rre: float
    num_images: int
    num_consecutive_pairs: int
    sim3_scale: float


def align_centers(
    ref_centers: np.ndarray, pred_centers: np.ndarray, *, with_scale: bool = True
) -> Sim3:
    """Sim(3) (or SE(3)) ``(s, R, t)`` with ``ref ≈ s R pred + t``, from [N, 3] centres."""
    return umeyama(pred_centers, ref_centers, with_scale=with_scale)


def _se3(world_from_cam: np.ndarray) -> np.ndarray:
    n = world_from_cam.shape[0]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :] = world_from_cam
    return T


def trajectory_errors(
    ref_world_from_cam: np.ndarray,
    pred_world_from_cam: np.ndarray,
    *,
    with_scale: bool = True,
) -> tuple[TrajectoryErrors, Sim3]:
    """ATE / RTE / RRE of a predicted trajectory against the reference.

    Args:
        ref_world_from_cam: [N, 3, 4] reference camera-to-world poses, in trajectory order
            (consecutive rows form the RPE pairs); only registered images.
        pred_world_from_cam: [N, 3, 4] predicted camera-to-world poses of the same images.
        with_scale: Sim(3) alignment (True) or SE(3).

    Returns:
        The errors and the fitted alignment ``pred -> ref``.

    Raises:
        ValueError: fewer than 2 poses, or the predicted centres all coincide.
    """
    ref = np.asarray(ref_world_from_cam, np.float64)
    pred = np.asarray(pred_world_from_cam, np.float64)
    sim = align_centers(ref[:, :, 3], pred[:, :, 3], with_scale=with_scale)
    s, R, t = sim
    aligned = np.empty_like(pred)
    aligned[:, :, :3] = R @ pred[:, :, :3]
    aligned[:, :, 3] = s * pred[:, :, 3] @ R.T + t
    d = np.linalg.norm(aligned[:, :, 3] - ref[:, :, 3], axis=1)
    P = _se3(ref)
    Q = _se3(aligned)
    P_rel = np.linalg.inv(P[:-1]) @ P[1:]
    Q_rel = np.linalg.inv(Q[:-1]) @ Q[1:]
    E = np.linalg.inv(P_rel) @ Q_rel
    rte = np.linalg.norm(E[:, :3, 3], axis=1)
    rre = np.degrees(relative_rotation_angle(np.eye(3), E[:, :3, :3]))
    errors = TrajectoryErrors(
        ate=float(np.sqrt(np.mean(d**2))),
        ate_mean=float(np.mean(d)),
        ate_median=float(np.median(d)),
        rte=float(np.sqrt(np.mean(rte**2))) if rte.size else 0.0,
        rre=float(np.sqrt(np.mean(rre**2))) if rre.size else 0.0,
        num_images=int(ref.shape[0]),
        num_consecutive_pairs=int(rte.size),
        sim3_scale=float(s),
    )
    return errors, sim
