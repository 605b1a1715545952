"""The cameras a workspace has produced so far, from its most refined finished stage."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import CameraSet


def aligned_cameras(workspace: Path) -> CameraSet:
    """The registered global cameras of ``align/cameras.parquet``, named by catalogue path."""
    from merg3r_flow.schemas.artifacts import AlignedCameraRow, CatalogRow
    from merg3r_flow.store import read_table

    rows = read_table(workspace / "align" / "cameras.parquet", AlignedCameraRow).to_pylist()
    catalog = read_table(workspace / "embed" / "catalog.parquet", CatalogRow).to_pylist()
    name = {r["image_id"]: r["relpath"] for r in catalog}
    reg = [r for r in rows if r["registered"]]
    return CameraSet(
        names=tuple(name[r["image_id"]] for r in reg),
        cam_from_world=np.array([r["cam_from_world"] for r in reg], np.float64).reshape(-1, 3, 4),
        K=np.array([r["K"] for r in reg], np.float64).reshape(-1, 3, 3),
        width=np.array([r["width"] for r in reg], np.int64),
        height=np.array([r["height"] for r in reg], np.int64),
    )


def workspace_cameras(workspace: Path) -> tuple[CameraSet, str]:
    """(cameras, where they came from): the exported COLMAP model when there is one, else the
    aligned cameras. InputError naming what to run when the workspace has neither."""
    from merg3r_flow.io.colmap import read_colmap_model
    from merg3r_flow.io.reference import find_colmap_model

    export = workspace / "export" / "sparse"
    model = find_colmap_model(export) if export.is_dir() else None
    if model is not None:
        return read_colmap_model(model)[0], str(model)
    if (workspace / "align" / "manifest.json").is_file():
        return aligned_cameras(workspace), str(workspace / "align" / "cameras.parquet")
    raise InputError(
        f"{workspace}: no cameras yet (no export/sparse model, no align output); run the "
        "pipeline up to `merg3r align` or pass --prediction MODEL_DIR"
    )
