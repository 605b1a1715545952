"""Load reference (ground-truth) cameras and geometry from the formats the project meets.

Accepted by :func:`load_reference`:

- a dataset folder with ``gt/`` holding a COLMAP model (``/work/shared/data/*`` layout;
  optional ``gt/points.ply``);
- a synthetic dataset written by ``merg3r synth``: ``gt/scene.json`` (frames with ``name``,
  ``video_index``, ``role`` = ``scene`` | ``distractor``), ``gt/`` COLMAP text model (scene
  frames only) and ``gt/points.ply`` (xyz, normals, rgb);
- a COLMAP model folder (text or binary), or a folder with ``sparse/0``, ``sparse`` or ``0``;
- a ``transforms.json`` file, or a folder holding one (NeRF synthetic / instant-ngp).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from merg3r_flow.errors import InputError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.io.colmap import is_colmap_model, read_colmap_model
from merg3r_flow.io.ply import read_ply
from merg3r_flow.io.transforms_json import read_transforms_json


@dataclass(frozen=True)
class Reference:
    """Reference cameras and optional geometry, in the reference's world frame and units.

    Attributes:
        cameras: reference cameras (``cam_from_world``, OpenCV axes and pixel centres).
        points: [P, 3] float64 reference points (world units), or ``None``.
        normals: [P, 3] unit normals of ``points``, or ``None``.
        distractors: names of images that belong to no reference (synthetic distractors);
            they are not counted as failures when a reconstruction leaves them out.
        video_order: image names in true video (capture) order, when known.
        source: the format read: ``"synth"``, ``"dataset"``, ``"colmap"`` or
            ``"transforms_json"``.
        path: the path the reference was loaded from.
    """

    cameras: CameraSet
    points: np.ndarray | None = None
    normals: np.ndarray | None = None
    distractors: tuple[str, ...] = ()
    video_order: tuple[str, ...] | None = None
    source: str = "colmap"
    path: str = ""


def find_colmap_model(path: Path) -> Path | None:
    """The COLMAP model folder at ``path``, ``path/sparse/0``, ``path/sparse`` or ``path/0``."""
    path = Path(path)
    for candidate in (path, path / "sparse" / "0", path / "sparse", path / "0"):
        if candidate.is_dir() and is_colmap_model(candidate):
            return candidate
    return None


def _read_points_ply(path: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    if not path.is_file():
        return None, None
    cloud = read_ply(path)
    xyz = np.asarray(cloud["xyz"], np.float64)
    normals = cloud.get("normals")
    return xyz, None if normals is None else np.asarray(normals, np.float64)


def _load_synth(root: Path) -> Reference:
    gt = root / "gt"
    scene_path = gt / "scene.json"
    try:
        scene = json.loads(scene_path.read_text())
        frames = scene["frames"]
        roles = {str(f["name"]): str(f["role"]) for f in frames}
        indices = {str(f["name"]): f.get("video_index") for f in frames}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(
            f"{scene_path}: cannot read frames (name, role, video_index) ({exc}); "
            "regenerate it with merg3r synth"
        ) from exc
    bad = sorted({r for r in roles.values() if r not in ("scene", "distractor")})
    if bad:
        raise InputError(f"{scene_path}: unknown frame roles {bad}; expected scene or distractor")
    cameras, _ = read_colmap_model(gt)
    distractors = tuple(n for n, r in roles.items() if r == "distractor")
    scene_names = [n for n, r in roles.items() if r == "scene"]
    missing = [n for n in scene_names if n not in cameras.index()]
    if missing:
        raise InputError(f"{gt}: scene frames {missing[:3]} of scene.json have no camera")
    video_order = None
    if scene_names and all(indices[n] is not None for n in scene_names):
        video_order = tuple(sorted(scene_names, key=lambda n: int(indices[n])))
    points, normals = _read_points_ply(gt / "points.ply")
    return Reference(
        cameras=cameras,
        points=points,
        normals=normals,
        distractors=distractors,
        video_order=video_order,
        source="synth",
        path=str(root),
    )


def _load_colmap(model: Path, source: str, root: Path) -> Reference:
    cameras, points = read_colmap_model(model)
    normals = None
    ply_points, ply_normals = _read_points_ply(model / "points.ply")
    if ply_points is not None:
        points, normals = ply_points, ply_normals
    return Reference(cameras=cameras, points=points, normals=normals, source=source, path=str(root))


def load_reference(path: Path) -> Reference:
    """Load reference cameras (and points when there are some) from ``path``.

    See the module docstring for the layouts accepted; the first that matches wins, in the
    order synthetic dataset, dataset with ``gt/``, COLMAP model, ``transforms.json``.

    Raises:
        InputError: nothing readable at ``path`` (the message lists what was expected), or
            the files found are malformed.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: reference not found; pass a dataset, COLMAP model or json")
    if path.is_file():
        if path.suffix.lower() == ".json":
            return Reference(
                cameras=read_transforms_json(path), source="transforms_json", path=str(path)
            )
        raise InputError(f"{path}: unsupported reference file; expected a transforms.json")
    if (path / "gt" / "scene.json").is_file():
        return _load_synth(path)
    if (path / "gt").is_dir() and is_colmap_model(path / "gt"):
        return _load_colmap(path / "gt", "dataset", path)
    model = find_colmap_model(path)
    if model is not None:
        return _load_colmap(model, "colmap", path)
    for name in ("transforms.json", "transforms_train.json"):
        if (path / name).is_file():
            return Reference(
                cameras=read_transforms_json(path / name),
                source="transforms_json",
                path=str(path / name),
            )
    raise InputError(
        f"{path}: no reference found; expected gt/ (dataset), a COLMAP model "
        "(cameras+images .txt/.bin, or sparse/0) or transforms.json"
    )
