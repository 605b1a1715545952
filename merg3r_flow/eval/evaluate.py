"""Evaluate predicted cameras (and optionally points) against a :class:`Reference`.

Matching is by image name. Reference images missing from the prediction are unregistered
failures: every pair that contains one has infinite error in RRA/RTA/AUC, and the registered
fraction is reported. Synthetic distractors (``Reference.distractors``) are not reference images;
predicted images that are in neither set are ignored (counted as ``num_extra``). ATE/RRE/RTE
use the registered images only. See :mod:`merg3r_flow.eval.camera_metrics` and
:mod:`merg3r_flow.eval.pointcloud_metrics` for the exact protocols; :func:`protocol_text`
records them in ``metrics.json``.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from merg3r_flow.eval.camera_metrics import (
    TrajectoryErrors,
    accuracy_under,
    pairwise_pose_errors,
    pose_auc,
    trajectory_errors,
)
from merg3r_flow.eval.pointcloud_metrics import (
    PointCloudMetrics,
    estimate_normals,
    icp_point_to_point,
    pointcloud_metrics,
)
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.geometry.sim3 import apply_sim3, compose_sim3
from merg3r_flow.io.reference import Reference
from merg3r_flow.schemas.base import JsonSchema
from merg3r_flow.store import write_json


class EvalOptions(BaseModel):
    """Options of :func:`evaluate`.

    Attributes:
        thresholds: RRA/RTA thresholds in degrees.
        auc_max_threshold: AUC integrates accuracy over 1..this many degrees.
        translation_ambiguity: ignore the sign of relative translations (VGGT default).
        icp: refine the point-cloud alignment with point-to-point ICP.
        icp_max_distance: ICP correspondence distance in reference units; ``None``: 5% of the
            reference cloud's bounding-box diagonal.
        icp_max_iterations: ICP iterations.
        normals_k: neighbours for PCA normals of clouds without normals.
        max_points: clouds larger than this are subsampled (seeded, without replacement).
        seed: subsampling seed.
    """

    model_config = ConfigDict(extra="forbid")

    thresholds: list[float] = Field(default_factory=lambda: [5.0, 15.0, 30.0])
    auc_max_threshold: int = Field(30, ge=1)
    translation_ambiguity: bool = True
    icp: bool = False
    icp_max_distance: float | None = Field(None, gt=0)
    icp_max_iterations: int = Field(50, ge=1)
    normals_k: int = Field(30, ge=3)
    max_points: int = Field(200_000, ge=10)
    seed: int = 0


class CameraMetrics(BaseModel):
    """Camera metrics; RRA/RTA/AUC in percent (0..100), keyed ``"RRA@5"`` etc."""

    model_config = ConfigDict(extra="forbid")

    rra: dict[str, float]
    rta: dict[str, float]
    auc: dict[str, float]
    num_pairs: int
    trajectory: TrajectoryErrors | None
    trajectory_note: str | None = None


class EvalResult(JsonSchema):
    """Everything ``metrics.json`` holds."""

    SCHEMA_NAME: ClassVar[str] = "metrics"
    SCHEMA_VERSION: ClassVar[int] = 1

    model_config = ConfigDict(extra="forbid")

    protocol: dict[str, str]
    reference_path: str
    reference_source: str
    num_reference_images: int
    num_registered: int
    registered_fraction: float
    unregistered: list[str]
    num_distractors_registered: int
    num_extra: int
    cameras: CameraMetrics
    points: PointCloudMetrics | None = None
    icp_used: bool = False
    options: EvalOptions


def protocol_text(options: EvalOptions) -> dict[str, str]:
    """A precise description of each metric, stored under ``"protocol"``."""
    amb = "sign-free min(a, 180-a)" if options.translation_ambiguity else "signed"
    return {
        "matching": "by image name; reference images absent from the prediction are failures "
        "(infinite pair errors); distractors and unknown predicted images are ignored",
        "relative_pose": "all pairs i<j; cam_i_from_cam_j = T_i T_j^-1 (T = cam_from_world); "
        "rotation error = geodesic angle of R_ij; translation error = angle between t_ij "
        f"directions ({amb}); DUSt3R/VGGT CO3D protocol",
        "RRA/RTA@t": "percent of all pairs with error < t degrees",
        "AUC@T": "percent; mean over t=1..T deg of the share of pairs with max(rot, trans) "
        "error < t (last bin inclusive), as VGGT calculate_auc_np",
        "trajectory": "Sim(3) Umeyama of predicted to reference camera centres (registered "
        "images); ATE = RMSE of centre distances; RTE/RRE = RMSE of translation norm / "
        "rotation angle (deg) of relative-pose errors between consecutive images in video "
        "order (reference order when unknown), camera-to-world; evo ape/rpe "
        "--align --correct_scale, delta 1 frame",
        "points": "prediction moved by the camera Sim(3)"
        + (" then point-to-point ICP" if options.icp else "")
        + "; accuracy = pred->ref NN distance, completion = ref->pred NN distance (mean, "
        "median); normal consistency = |n.n_nn| averaged over both directions (PCA normals, "
        f"k={options.normals_k}, where a cloud has none); Spann3R/CUT3R protocol",
    }


def _subsample(n: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.sort(rng.choice(n, size=max_points, replace=False))


def evaluate(
    reference: Reference,
    predicted: CameraSet,
    *,
    pred_points: np.ndarray | None = None,
    pred_normals: np.ndarray | None = None,
    options: EvalOptions | None = None,
) -> EvalResult:
    """Compare predicted cameras (and points) with the reference.

    Args:
        reference: reference cameras, optional points/normals, distractors, video order.
        predicted: predicted cameras (any world frame and scale); matched by name.
        pred_points: optional [P, 3] predicted points in the prediction's world frame.
        pred_normals: optional [P, 3] normals of ``pred_points``.
        options: metric options.

    Returns:
        :class:`EvalResult`; ``points`` is set when both clouds exist and at least 3 images
        are registered.
    """
    opts = options or EvalOptions()
    distractors = set(reference.distractors)
    # sorted by name: the pair directions (i < j) and the fallback trajectory order do not
    # depend on the order of either model's files (the translation error is not symmetric)
    ref_names = sorted(n for n in reference.cameras.names if n not in distractors)
    ref = reference.cameras.select(ref_names)
    pred_index = predicted.index()
    registered = np.array([n in pred_index for n in ref_names], bool)
    reg_names = [n for n, r in zip(ref_names, registered, strict=True) if r]
    pred_full = np.repeat(np.eye(3, 4)[None], len(ref_names), axis=0)
    if reg_names:
        rows = [i for i, r in enumerate(registered) if r]
        pred_full[rows] = predicted.select(reg_names).cam_from_world

    rot, trans = pairwise_pose_errors(
        ref.cam_from_world,
        pred_full,
        registered,
        translation_ambiguity=opts.translation_ambiguity,
    )
    rra = {f"RRA@{t:g}": accuracy_under(rot, t) for t in opts.thresholds}
    rta = {f"RTA@{t:g}": accuracy_under(trans, t) for t in opts.thresholds}
    auc = {f"AUC@{opts.auc_max_threshold}": pose_auc(rot, trans, opts.auc_max_threshold)}

    traj = None
    note = None
    sim = None
    order = [n for n in (reference.video_order or ref_names) if n in pred_index]
    in_order = set(order)
    order += [n for n in reg_names if n not in in_order]
    if len(order) >= 3:
        ref_traj = ref.select(order).world_from_cam()
        pred_traj = predicted.select(order).world_from_cam()
        try:
            traj, sim = trajectory_errors(ref_traj, pred_traj)
        except ValueError as exc:
            note = f"trajectory metrics skipped: {exc}"
    else:
        note = f"trajectory metrics need >= 3 registered images, got {len(order)}"

    points = None
    icp_used = False
    if pred_points is not None and reference.points is not None and sim is not None:
        rng = np.random.default_rng(opts.seed)
        ref_pts = np.asarray(reference.points, np.float64)
        ri = _subsample(ref_pts.shape[0], opts.max_points, rng)
        pi = _subsample(np.asarray(pred_points).shape[0], opts.max_points, rng)
        ref_pts = ref_pts[ri]
        pts = apply_sim3(sim, np.asarray(pred_points, np.float64)[pi])
        R_align = sim[1]
        ref_n = None if reference.normals is None else np.asarray(reference.normals)[ri]
        pred_n = None if pred_normals is None else np.asarray(pred_normals)[pi] @ R_align.T
        if opts.icp:
            diag = float(np.linalg.norm(ref_pts.max(axis=0) - ref_pts.min(axis=0)))
            max_d = opts.icp_max_distance or 0.05 * max(diag, 1e-12)
            step = icp_point_to_point(
                pts, ref_pts, max_distance=max_d, max_iterations=opts.icp_max_iterations
            )
            pts = apply_sim3(step, pts)
            if pred_n is not None:
                pred_n = pred_n @ step[1].T
            sim = compose_sim3(step, sim)
            icp_used = True
        if ref_n is None and ref_pts.shape[0] >= 3:
            ref_n = estimate_normals(ref_pts, opts.normals_k)
        if pred_n is None and pts.shape[0] >= 3:
            pred_n = estimate_normals(pts, opts.normals_k)
        points = pointcloud_metrics(pts, ref_pts, pred_n, ref_n)

    n_ref = len(ref_names)
    ref_set = set(ref_names)
    return EvalResult(
        protocol=protocol_text(opts),
        reference_path=reference.path,
        reference_source=reference.source,
        num_reference_images=n_ref,
        num_registered=len(reg_names),
        registered_fraction=float(len(reg_names) / n_ref) if n_ref else 0.0,
        unregistered=[n for n, r in zip(ref_names, registered, strict=True) if not r],
        num_distractors_registered=sum(1 for n in predicted.names if n in distractors),
        num_extra=sum(1 for n in predicted.names if n not in distractors and n not in ref_set),
        cameras=CameraMetrics(
            rra=rra,
            rta=rta,
            auc=auc,
            num_pairs=int(rot.size),
            trajectory=traj,
            trajectory_note=note,
        ),
        points=points,
        icp_used=icp_used,
        options=opts,
    )


def write_metrics_json(path: Path, result: EvalResult) -> None:
    """Write ``result`` to ``path`` atomically, stamped with its schema (artifact store)."""
    write_json(Path(path), result)
