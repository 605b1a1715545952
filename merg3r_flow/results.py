"""The cameras a workspace has produced so far, from its most refined finished stage."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import CameraSet


@dataclass(frozen=True)
class AlignedImages:
    """The registered images of ``align/cameras.parquet`` with their cameras.

    Attributes:
        image_ids: [N] catalogue ids, ascending.
        cam_from_world: [N, 3, 4] world frame.
        K: [N, 3, 3] original pixels.
        width, height: [N] original image sizes.
        primary_subset: [N] subset whose depth and scale each image follows.
    """

    image_ids: np.ndarray
    cam_from_world: np.ndarray
    K: np.ndarray
    width: np.ndarray
    height: np.ndarray
    primary_subset: np.ndarray

    def index(self) -> dict[int, int]:
        return {int(i): n for n, i in enumerate(self.image_ids)}


def read_aligned(align_dir: Path) -> AlignedImages:
    """The registered cameras of ``align/cameras.parquet``, by ascending image id."""
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.schemas.artifacts import AlignedCameraRow
    from merg3r_flow.store import read_table

    rows = read_table(artifact_path(align_dir, "align", "cameras"), AlignedCameraRow).to_pylist()
    reg = sorted((r for r in rows if r["registered"]), key=lambda r: r["image_id"])
    return AlignedImages(
        image_ids=np.array([r["image_id"] for r in reg], np.int64),
        cam_from_world=np.array([r["cam_from_world"] for r in reg], np.float64).reshape(-1, 3, 4),
        K=np.array([r["K"] for r in reg], np.float64).reshape(-1, 3, 3),
        width=np.array([r["width"] for r in reg], np.int64),
        height=np.array([r["height"] for r in reg], np.int64),
        primary_subset=np.array([r["primary_subset"] for r in reg], np.int64),
    )


def read_registered(align_dir: Path, track_dir: Path) -> AlignedImages:
    """The cameras bundle adjustment starts from: the registered cameras of
    ``align/cameras.parquet`` with ``track``'s changes applied (``track/cameras.parquet``): the
    images it registered against the tracks are added, the aligned cameras it re-localised take
    their new pose, those it dropped leave (``primary_subset`` -1: no subset depth), by
    ascending image id. A workspace whose ``track`` wrote no cameras file gives align's cameras
    alone."""
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.schemas.matching import LocalisedCameraRow
    from merg3r_flow.store import read_table

    aligned = read_aligned(align_dir)
    path = artifact_path(track_dir, "track", "cameras")
    if not path.is_file():
        return aligned
    changes = {int(r["image_id"]): r for r in read_table(path, LocalisedCameraRow).to_pylist()}
    if not any(r["registered"] or r["aligned"] for r in changes.values()):
        return aligned
    cams: dict[int, tuple[np.ndarray, np.ndarray, int, int, int]] = {
        int(i): (aligned.cam_from_world[n], aligned.K[n], int(aligned.width[n]),
                 int(aligned.height[n]), int(aligned.primary_subset[n]))
        for n, i in enumerate(aligned.image_ids)
    }  # fmt: skip
    for image_id, r in changes.items():
        if r["registered"]:
            cams[image_id] = (
                np.asarray(r["cam_from_world"], np.float64).reshape(3, 4),
                np.asarray(r["K"], np.float64).reshape(3, 3),
                int(r["width"]), int(r["height"]), -1,
            )  # fmt: skip
        elif r["aligned"]:
            cams.pop(image_id, None)
    ids = sorted(cams)
    return AlignedImages(
        image_ids=np.array(ids, np.int64),
        cam_from_world=np.array([cams[i][0] for i in ids], np.float64).reshape(-1, 3, 4),
        K=np.array([cams[i][1] for i in ids], np.float64).reshape(-1, 3, 3),
        width=np.array([cams[i][2] for i in ids], np.int64),
        height=np.array([cams[i][3] for i in ids], np.int64),
        primary_subset=np.array([cams[i][4] for i in ids], np.int64),
    )


def aligned_cameras(workspace: Path) -> CameraSet:
    """The registered global cameras of ``align/cameras.parquet``, named by catalogue path."""
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.schemas.artifacts import CatalogRow
    from merg3r_flow.store import read_table

    images = read_aligned(workspace / "align")
    catalog_path = artifact_path(workspace / "embed", "embed", "catalog")
    catalog = read_table(catalog_path, CatalogRow).to_pylist()
    name = {r["image_id"]: r["relpath"] for r in catalog}
    return CameraSet(
        names=tuple(name[int(i)] for i in images.image_ids),
        cam_from_world=images.cam_from_world,
        K=images.K,
        width=images.width,
        height=images.height,
    )


def workspace_cameras(workspace: Path) -> tuple[CameraSet, str]:
    """(cameras, where they came from): the exported COLMAP model when there is one, else the
    aligned cameras. InputError naming what to run when the workspace has neither."""
    from merg3r_flow.artifacts import artifact_path
    from merg3r_flow.io.colmap import read_colmap_model
    from merg3r_flow.io.reference import find_colmap_model

    export = artifact_path(workspace / "export", "export", "model")
    model = find_colmap_model(export) if export.is_dir() else None
    if model is not None:
        return read_colmap_model(model)[0], str(model)
    if (workspace / "align" / "manifest.json").is_file():
        cameras = artifact_path(workspace / "align", "align", "cameras")
        return aligned_cameras(workspace), str(cameras)
    raise InputError(
        f"{workspace}: no cameras yet (no export/sparse model, no align output); run the "
        "pipeline up to `merg3r align` or pass --prediction MODEL_DIR"
    )
