"""``merg3r view``: a self-contained HTML page with our own small WebGL viewer.

The page (template ``viewer.html`` next to this module) embeds its data as base64 arrays:

- cameras: ``pose`` float32 [C * 12] (``cam_from_world`` 3x4 row-major, world frame),
  ``intrinsics`` float32 [C * 4] (fx, fy, cx, cy; original pixels, OpenCV centres), ``size``
  float32 [C * 2] (width, height), ``subset`` float32 [C] (align's primary subset, -1: none);
  after-BA cameras when ``bundle-adjust`` has run, else the aligned ones;
- layers: ``xyz`` float32 [P * 3] (world) and ``rgb`` uint8 [P * 3] per cloud: aligned (track
  points in the align frame), after BA, dense (``export/dense.ply``), each sampled to at most
  ``max_points`` (seeded, without replacement).

No external script or URL is referenced. After drawing, the page sets ``data-cameras`` and
``data-points`` on ``<body>``: the counts it uploaded to WebGL, computed in JavaScript from the
decoded arrays.
"""

from __future__ import annotations

import base64
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from merg3r_flow.errors import InputError, UserError
from merg3r_flow.inspect.plots import subsample_indices
from merg3r_flow.workspace import Workspace

_PLACEHOLDER = "/*MERG3R_DATA*/null"


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def load_cameras(ws: Workspace) -> tuple[dict[str, np.ndarray], str]:
    """The cameras to show and their source ('after BA' or 'aligned').

    Returns:
        ({"pose": [C, 3, 4], "K": [C, 3, 3], "size": [C, 2], "subset": [C]}, source).
    Raises:
        InputError: neither ``bundle-adjust/cameras.parquet`` nor ``align/cameras.parquet``
            exists, or one that exists is damaged (the message names it and the rerun).
    """
    from merg3r_flow.schemas.artifacts import AlignedCameraRow
    from merg3r_flow.schemas.bundle import BACameraRow
    from merg3r_flow.store import read_table

    subset_of: dict[int, int] = {}
    damaged: list[str] = []  # files that exist but cannot be read

    def read(stage: str, row: type) -> Any:
        path = ws.artifact(stage, "cameras")
        try:
            return read_table(path, row)
        except UserError as exc:
            if path.exists():
                damaged.append(
                    f"{stage}/cameras.parquet is damaged ({' '.join(str(exc).split())}); "
                    f"rerun `merg3r {stage} {ws.root} --force`"
                )
            return None

    aligned = read("align", AlignedCameraRow)
    if aligned is not None:
        for i, s in zip(
            aligned.column("image_id").to_pylist(),
            aligned.column("primary_subset").to_pylist(),
            strict=True,
        ):
            subset_of[i] = -1 if s is None else int(s)
    table, source = read("bundle-adjust", BACameraRow), "after BA"
    if damaged:  # never a silent fall back to older cameras
        raise InputError(f"{ws.root}: {'; '.join(damaged)}")
    if table is None:
        table, source = aligned, "aligned"
    if table is None:
        raise InputError(
            f"{ws.root}: no cameras yet (bundle-adjust/cameras.parquet or "
            "align/cameras.parquet); run the pipeline up to align first"
        )
    rows = [
        r
        for r in table.select(
            ["image_id", "registered", "cam_from_world", "K", "width", "height"]
        ).to_pylist()
        if r["registered"] and r["cam_from_world"] is not None and r["K"] is not None
    ]
    return (
        {
            "pose": np.array([r["cam_from_world"] for r in rows], np.float64).reshape(-1, 3, 4),
            "K": np.array([r["K"] for r in rows], np.float64).reshape(-1, 3, 3),
            "size": np.array([[r["width"], r["height"]] for r in rows], np.float64).reshape(-1, 2),
            "subset": np.array([subset_of.get(r["image_id"], -1) for r in rows], np.float64),
        },
        source,
    )


def _table_cloud(path: Path, schema: Any) -> tuple[np.ndarray, np.ndarray]:
    from merg3r_flow.store import column_numpy, read_table

    t = read_table(path, schema)
    xyz = np.stack([column_numpy(t.column(c)) for c in "xyz"], axis=1).astype(np.float64)
    rgb = np.stack([column_numpy(t.column(c)) for c in "rgb"], axis=1).astype(np.uint8)
    return xyz, rgb


def _dense_cloud(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from merg3r_flow.io.ply import read_ply

    cloud = read_ply(path)
    xyz = np.asarray(cloud["xyz"], dtype=np.float64)
    rgb = cloud.get("rgb")
    rgb = np.full((len(xyz), 3), 200, np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    return xyz, rgb


def load_layers(ws: Workspace, max_points: int) -> tuple[list[dict[str, Any]], list[str]]:
    """The point layers (name, xyz [P, 3], rgb [P, 3], total before sampling) and notes about
    layers that are absent or unreadable."""
    from merg3r_flow.schemas.bundle import BAPointRow
    from merg3r_flow.schemas.matching import TrackRow

    sources = [
        ("aligned (track points)", ws.artifact("track", "tracks"), TrackRow),
        ("after BA", ws.artifact("bundle-adjust", "points"), BAPointRow),
        ("dense", ws.artifact("export", "dense_ply"), None),
    ]
    layers: list[dict[str, Any]] = []
    notes: list[str] = []
    for name, path, schema in sources:
        if not path.exists():
            notes.append(f"{name}: not available ({path.parent.name} has not run)")
            continue
        try:
            xyz, rgb = _dense_cloud(path) if schema is None else _table_cloud(path, schema)
        except UserError as exc:
            notes.append(f"{name}: unreadable ({' '.join(str(exc).split())})")
            continue
        finite = np.all(np.isfinite(xyz), axis=1)
        xyz, rgb = xyz[finite], rgb[finite]
        idx = subsample_indices(len(xyz), max_points)
        layers.append({"name": name, "xyz": xyz[idx], "rgb": rgb[idx], "total": len(xyz)})
    return layers, notes


def viewer_data(ws: Workspace, max_points: int = 200_000) -> dict[str, Any]:
    """The JSON document embedded in the page (arrays as base64)."""
    cams, source = load_cameras(ws)
    layers, notes = load_layers(ws, max_points)
    K = cams["K"]
    intrinsics = np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], axis=1)
    return {
        "title": f"merg3r-flow: {ws.root.name}",
        "cameras": {
            "source": source,
            "pose": _b64(cams["pose"].reshape(-1), "<f4"),
            "intrinsics": _b64(intrinsics.reshape(-1), "<f4"),
            "size": _b64(cams["size"].reshape(-1), "<f4"),
            "subset": _b64(cams["subset"], "<f4"),
        },
        "layers": [
            {
                "name": layer["name"],
                "total": layer["total"],
                "xyz": _b64(layer["xyz"].reshape(-1), "<f4"),
                "rgb": _b64(layer["rgb"].reshape(-1), "u1"),
            }
            for layer in layers
        ],
        "notes": notes,
    }


def render_viewer(ws: Workspace, max_points: int = 200_000) -> str:
    """The viewer page's HTML text."""
    if not ws.root.is_dir():
        raise InputError(f"{ws.root}: no such workspace directory; give the scene workspace")
    template = resources.files("merg3r_flow.inspect").joinpath("viewer.html").read_text("utf-8")
    if _PLACEHOLDER not in template:
        raise RuntimeError("viewer.html has no data placeholder")
    payload = json.dumps(viewer_data(ws, max_points), separators=(",", ":")).replace("</", "<\\/")
    return template.replace(_PLACEHOLDER, payload, 1)


def write_viewer(ws: Workspace, out: Path, max_points: int = 200_000) -> Path:
    """Write the viewer page (atomically) to ``out``; returns the path."""
    from merg3r_flow.store import atomic_path

    text = render_viewer(ws, max_points)
    out = Path(out)
    with atomic_path(out) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return out
