"""Write a synthetic dataset folder (images + exact ground truth), atomically and streaming.

Layout of ``OUT`` (read by the reference loaders and the evaluation):

- ``images/<name>``: 8-bit RGB PNG or JPEG, names ``img_<number>.<ext>``; with shuffle the
  number is a random permutation of the video index.
- ``gt/cameras.txt, images.txt, points3D.txt``: COLMAP text model of the scene frames
  (PINHOLE, one camera per distinct size and focal length; points3D: a subsample of the
  reference cloud, empty tracks).
- ``gt/depth.zarr``: zarr v3 group, array ``depth`` [N, H, W] float32 z-depth (m, 0 = no hit),
  chunks (1, H, W), rows in the order of the group attribute ``image_names``; the attribute
  ``image_sizes`` holds each row's (width, height): an ``internet`` collection's frames differ
  in size, each stored at the top-left of a grid as large as the largest (zeros elsewhere).
- ``gt/points.ply``: reference cloud (float32 xyz, normals; uint8 rgb) of the surfaces seen.
- ``gt/scene.json``: generator, version, options, units and every frame's name, video index
  and role (scene / distractor).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path

import numpy as np

import merg3r_flow
from merg3r_flow.errors import UserError
from merg3r_flow.geometry.cameras import CameraSet
from merg3r_flow.store import atomic_path
from merg3r_flow.synth.collection import FrameLook, apply_look, exif_bytes, frame_looks
from merg3r_flow.synth.options import SynthOptions, SynthSummary
from merg3r_flow.synth.pointcloud import mark_visible, sample_candidates
from merg3r_flow.synth.render import render_view
from merg3r_flow.synth.scene import Scene
from merg3r_flow.synth.scenes import SCENE_NAMES, build_scene
from merg3r_flow.synth.trajectories import make_trajectory

#: the scene distractor frames are drawn from, per main scene.
DISTRACTOR_SCENE = {"room": "facade", "turntable": "house", "house": "turntable", "facade": "room"}
#: most reference-cloud points copied into the COLMAP points3D file.
COLMAP_POINTS = 20_000


def _stream(seed: int, purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, 1000 + purpose]))


@lru_cache(maxsize=4)
def cached_scene(name: str, seed: int, texture_size: int, texture_tiling: str = "cells") -> Scene:
    """``build_scene`` memoised (texture generation dominates small datasets), its textures
    covering large surfaces by ``texture_tiling`` (:class:`~.textures.SurfaceMaps`)."""
    scene = build_scene(name, seed, texture_size)
    if texture_tiling == scene.maps.tiling:
        return scene
    return dataclasses.replace(scene, maps=dataclasses.replace(scene.maps, tiling=texture_tiling))


def frame_plan(options: SynthOptions) -> list[dict[str, object]]:
    """Every frame in video order: name, video index, role and index within its trajectory.

    Distractors sit at random video positions; scene frames keep their trajectory order.
    """
    n, d = options.num_frames, options.distractors
    total = n + d
    rng = _stream(options.seed, 3)
    is_distractor = np.zeros(total, bool)
    if d:
        is_distractor[rng.choice(total, size=d, replace=False)] = True
    numbers = rng.permutation(total) if options.shuffle else np.arange(total)
    digits = max(5, len(str(total - 1)))
    ext = options.image_format
    plan: list[dict[str, object]] = []
    counters = {"scene": 0, "distractor": 0}
    for pos in range(total):
        role = "distractor" if is_distractor[pos] else "scene"
        plan.append(
            {
                "name": f"img_{int(numbers[pos]):0{digits}d}.{ext}",
                "video_index": pos,
                "role": role,
                "trajectory_index": counters[role],
            }
        )
        counters[role] += 1
    return plan


def _write_image(path: Path, rgb: np.ndarray, image_format: str, exif: bytes | None = None) -> None:
    """Write uint8 RGB [H, W, 3] as PNG or JPEG (quality 95), with an EXIF block if given."""
    import cv2

    if exif is not None:
        from PIL import Image

        kind = "JPEG" if image_format == "jpg" else "PNG"
        extra = {"quality": 95} if kind == "JPEG" else {"compress_level": 3}
        Image.fromarray(rgb).save(path, kind, exif=exif, **extra)
        return

    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, 95]
        if image_format == "jpg"
        else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    )
    if not cv2.imwrite(str(path), bgr, params):
        raise OSError(f"cannot write image {path}")


def _check_target(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: exists and is not a folder; choose another output path")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise UserError(
            f"{out_dir}: output folder exists and is not empty; pass --overwrite to replace it"
        )


def _write_dataset(
    options: SynthOptions, root: Path, progress: Callable[[int, int], None] | None
) -> int:
    """Render and write the whole dataset into ``root``; returns the reference-cloud size."""
    import zarr

    from merg3r_flow.io.colmap import write_colmap_model
    from merg3r_flow.io.ply import write_ply

    N = options.num_frames
    looks = frame_looks(
        options.collection, N, options.width, options.height, options.fov_deg,
        _stream(options.seed, 5),
    )  # fmt: skip
    distractor_looks = frame_looks(
        options.collection, options.distractors, options.width, options.height,
        options.fov_deg, _stream(options.seed, 6),
    )  # fmt: skip
    H = max(look.height for look in looks)
    W = max(look.width for look in looks)
    scene = cached_scene(options.scene, options.seed, options.texture_size, options.texture_tiling)
    cams = make_trajectory(scene, options.resolved_trajectory(), N, _stream(options.seed, 1))
    plan = frame_plan(options)
    distractor_scene: Scene | None = None
    distractor_cams = np.zeros((0, 3, 4))
    if options.distractors:
        other = DISTRACTOR_SCENE[options.scene]
        distractor_scene = cached_scene(
            other, options.seed + 7919, options.texture_size, options.texture_tiling
        )
        distractor_cams = make_trajectory(
            distractor_scene, "random", options.distractors, _stream(options.seed, 2)
        )

    images = root / "images"
    gt = root / "gt"
    images.mkdir(parents=True)
    gt.mkdir()
    scene_names = [str(f["name"]) for f in plan if f["role"] == "scene"]
    group = zarr.open_group(str(gt / "depth.zarr"), mode="w", zarr_format=3)
    group.attrs["image_names"] = scene_names
    group.attrs["image_sizes"] = [[look.width, look.height] for look in looks]
    group.attrs["units"] = "scene units (metres); z-depth; 0 where the ray hits nothing"
    depth = group.create_array(
        "depth", shape=(N, H, W), chunks=(1, H, W), dtype="float32", fill_value=0.0
    )
    xyz, normals, rgb = sample_candidates(scene, options.cloud_points, _stream(options.seed, 4))
    seen = np.zeros(xyz.shape[0], bool)

    for k, frame in enumerate(plan):
        i = int(frame["trajectory_index"])  # type: ignore[call-overload]
        look: FrameLook
        if frame["role"] == "scene":
            look = looks[i]
            w, h = look.width, look.height
            img, dep = render_view(scene, cams[i], look.K, w, h, options.antialias)
            full = np.zeros((H, W), np.float32)
            full[:h, :w] = dep
            depth[i] = full
            mark_visible(scene, xyz, normals, seen, cams[i], look.K, w, h)
        else:
            assert distractor_scene is not None
            look = distractor_looks[i]
            img, _ = render_view(
                distractor_scene, distractor_cams[i], look.K, look.width, look.height,
                options.antialias,
            )  # fmt: skip
        _write_image(
            images / str(frame["name"]), apply_look(img, look), options.image_format,
            exif_bytes(look),
        )  # fmt: skip
        if progress is not None:
            progress(k + 1, len(plan))

    xyz, normals, rgb = xyz[seen], normals[seen], rgb[seen]
    write_ply(
        gt / "points.ply", xyz.astype(np.float32), normals=normals.astype(np.float32), rgb=rgb
    )
    pick = np.linspace(0, len(xyz) - 1, min(COLMAP_POINTS, len(xyz))).astype(np.int64)
    cameras = CameraSet(
        names=tuple(scene_names),
        cam_from_world=cams,
        K=np.stack([look.K for look in looks]),
        width=np.array([look.width for look in looks]),
        height=np.array([look.height for look in looks]),
    )
    write_colmap_model(gt, cameras, points=xyz[pick], colors=rgb[pick])
    meta = {
        "generator": "merg3r-flow synth",
        "version": merg3r_flow.__version__,
        "options": options.model_dump(mode="json"),
        "units": "scene units (metres)",
        "world_frame": "z up; cameras cam_from_world, OpenCV axes",
        "scene_frames": N,
        "distractor_scene": DISTRACTOR_SCENE[options.scene] if options.distractors else None,
        "frames": plan,
    }
    (gt / "scene.json").write_text(json.dumps(meta, indent=1) + "\n")
    return len(xyz)


def generate(
    options: SynthOptions,
    out_dir: Path,
    *,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> SynthSummary:
    """Render a synthetic dataset into ``out_dir`` (layout in this module's docstring).

    Frames are rendered and written one by one (memory does not grow with N). Everything goes to
    a temporary sibling folder that is renamed to ``out_dir`` at the end, so a crash never
    leaves a half-written dataset under the final name.

    Args:
        options: what to render.
        out_dir: output folder; must be absent or empty unless ``overwrite``.
        overwrite: replace an existing non-empty ``out_dir``.
        progress: optional callback ``(frames_done, frames_total)``.

    Raises:
        UserError: ``out_dir`` is a file, or is non-empty without ``overwrite``.
    """
    if options.scene not in SCENE_NAMES:  # guarded by the Literal; kept for direct callers
        raise UserError(f"unknown scene {options.scene!r}; choose one of {SCENE_NAMES}")
    out_dir = Path(out_dir)
    _check_target(out_dir, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with atomic_path(out_dir) as tmp:
        cloud = _write_dataset(options, tmp, progress)
    seconds = time.perf_counter() - start
    total = options.num_frames + options.distractors
    return SynthSummary(
        out_dir=out_dir,
        scene=options.scene,
        trajectory=options.resolved_trajectory(),
        num_frames=options.num_frames,
        num_distractors=options.distractors,
        width=options.width,
        height=options.height,
        cloud_points=cloud,
        seconds=seconds,
        frames_per_second=total / max(seconds, 1e-9),
    )
