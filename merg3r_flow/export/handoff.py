"""Hand-off outputs of ``export``: the registered images beside the model, and a nerfstudio
``transforms.json``, so that nerfstudio, gsplat and COLMAP-reading tools open ``W/export``
directly.

Images (``images/``, one entry per image of the COLMAP model, under the model's image name,
sub-folders included; nothing else, since gsplat's COLMAP parser pairs the model's images
with the folder's files by sorted name):

- ``link`` (default): a symbolic link per image. The link is *relative* when its target lies
  inside the workspace (video frames extracted by ``embed`` into ``W/embed/``), so that moving
  the whole workspace keeps them valid, and *absolute* when the target is outside (the user's
  image folder), so that moving or copying ``W`` or ``W/export`` elsewhere keeps them valid.
  Where the file system refuses symbolic links (``OSError``), the image is copied instead and
  the fall-back is counted and noted.
- ``copy``: the files' bytes, copied.
- An image whose EXIF orientation is not the identity is always written as a re-encoded,
  upright copy (same format and extension; JPEG at quality 95): the model's cameras are those
  of the displayed (oriented) image, while COLMAP, nerfstudio and gsplat read the stored
  pixels without applying EXIF orientation.

The folder is written into a temporary sibling and renamed onto ``images/`` once complete
(:func:`merg3r_flow.store.atomic_path`), so a killed export leaves no half-filled folder.

``transforms.json``: see :func:`merg3r_flow.io.transforms_json.write_transforms_json`; the
cameras are read back from the model itself (:func:`cameras_from_reconstruction`), so the file
and the model cannot disagree.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from merg3r_flow.errors import InputError

ImagesMode = Literal["link", "copy", "none"]


@dataclass
class ImageCounts:
    """What :func:`write_images` did: images linked, copied (bytes as they are), written upright
    (EXIF orientation applied), and links that fell back to a copy (with the first reason)."""

    linked: int = 0
    copied: int = 0
    oriented: int = 0
    link_fallbacks: int = 0
    notes: list[str] = field(default_factory=list)


def link_target(source: Path, link: Path, workspace_root: Path) -> str:
    """What the link ``link`` (its final place) stores to reach ``source``: a path relative to
    the link's folder when ``source`` is inside ``workspace_root``, else ``source`` absolute."""
    source = Path(os.path.abspath(source))
    root = Path(os.path.abspath(workspace_root))
    if source.is_relative_to(root):
        return os.path.relpath(source, start=os.path.abspath(link.parent))
    return str(source)


def _write_upright(source: Path, dest: Path) -> None:
    from PIL import Image, ImageOps

    with Image.open(source) as im:
        fmt = im.format
        upright = ImageOps.exif_transpose(im)
        options: dict[str, Any] = {"quality": 95} if fmt == "JPEG" else {}
        upright.save(dest, format=fmt, **options)


def write_images(
    final: Path,
    sources: dict[str, Path],
    mode: Literal["link", "copy"],
    workspace_root: Path,
) -> ImageCounts:
    """Write the folder ``final`` holding ``sources`` (image name -> file), atomically.

    Raises:
        InputError: a name that could leave the folder, or a source file that is gone.
    """
    from merg3r_flow.catalog import check_relpath
    from merg3r_flow.imageio import probe_image
    from merg3r_flow.store import atomic_path

    counts = ImageCounts()
    final = Path(final)
    with atomic_path(final) as tmp:
        tmp.mkdir()
        for name in sorted(sources):
            source = Path(sources[name])
            rel = check_relpath(name)
            if not source.is_file():
                raise InputError(
                    f"{source}: image file is gone (needed for export/images); restore it or "
                    "pass --image-files none"
                )
            dest = tmp / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            if probe_image(source).orientation != 1:
                _write_upright(source, dest)
                counts.oriented += 1
                continue
            if mode == "link":
                # the temporary folder is a sibling of ``final``: same depth, same relative path
                target = link_target(source, final / rel, workspace_root)
                try:
                    os.symlink(target, dest)
                    counts.linked += 1
                    continue
                except OSError as exc:
                    counts.link_fallbacks += 1
                    if not counts.notes:
                        counts.notes.append(
                            f"symbolic links are not possible in {final.parent} ({exc}); "
                            "images are copied instead"
                        )
            shutil.copyfile(source, dest)
            counts.copied += 1
    return counts


def image_sources(rec: Any, paths: dict[int, Path], names: dict[int, str]) -> dict[str, Path]:
    """Image name -> file of every image of the model ``rec`` (``paths``: catalogue image id ->
    file; ``names``: catalogue image id -> name written in the model)."""
    id_of = {name: i for i, name in names.items()}
    out = {}
    for image in rec.images.values():
        image_id = id_of.get(image.name)
        if image_id is None or image_id not in paths:
            raise InputError(
                f"embed/catalog.parquet: image {image.name} of the model is not a usable "
                "catalogued image; rerun the pipeline"
            )
        out[image.name] = paths[image_id]
    return out


def write_transforms(path: Path, rec: Any, *, image_dir: str, ply_file: str | None) -> int:
    """Write the nerfstudio ``transforms.json`` of the model ``rec``; returns its frame count."""
    from merg3r_flow.io.colmap import cameras_from_reconstruction
    from merg3r_flow.io.transforms_json import write_transforms_json

    cameras = cameras_from_reconstruction(rec, where=str(path))
    write_transforms_json(path, cameras, image_dir=image_dir, ply_file_path=ply_file)
    return len(cameras.names)
