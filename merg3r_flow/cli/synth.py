"""``merg3r synth``: render a synthetic dataset with exact ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from merg3r_flow.synth.options import SceneName, TextureTiling, TrajectoryName


def synth_command(
    out: Annotated[Path, typer.Argument(help="output dataset folder (images/ and gt/)")],
    scene: Annotated[
        SceneName, typer.Option(help="scene: room, turntable, house or facade")
    ] = "room",
    trajectory: Annotated[
        TrajectoryName | None,
        typer.Option(help="camera path: orbit, walk or random (default: the scene's own)"),
    ] = None,
    frames: Annotated[int, typer.Option(help="number of scene frames (10..10000)")] = 60,
    width: Annotated[int, typer.Option(help="image width in pixels")] = 320,
    height: Annotated[int, typer.Option(help="image height in pixels")] = 240,
    fov: Annotated[float, typer.Option(help="horizontal field of view in degrees")] = 60.0,
    shuffle: Annotated[
        bool, typer.Option("--shuffle/--no-shuffle", help="name images in random order")
    ] = True,
    distractors: Annotated[int, typer.Option(help="frames of a different scene to insert")] = 0,
    seed: Annotated[int, typer.Option(help="random seed (same seed, same bytes)")] = 0,
    image_format: Annotated[str, typer.Option("--image-format", help="png or jpg")] = "png",
    collection: Annotated[
        str,
        typer.Option(
            help="video (one camera) or internet (photos of a landmark: random viewpoints, "
            "per-photo sizes, focal lengths, EXIF camera models, exposure, occluders)"
        ),
    ] = "video",
    texture_size: Annotated[
        int,
        typer.Option(help="side of the texture images in texels (a power of two, 32..2048)"),
    ] = 512,
    texture_tiling: Annotated[
        TextureTiling,
        typer.Option(
            help="cells (each texture period at its own offset) or mirrored (the renders "
            "before 5be7a13, symmetric about every fold crossing)"
        ),
    ] = "cells",
    cloud_points: Annotated[
        int, typer.Option(help="candidate surface samples for the reference point cloud")
    ] = 200_000,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="replace a non-empty output folder")
    ] = False,
) -> None:
    """Render a textured synthetic scene into OUT with exact ground truth.

    Writes OUT/images/ (PNG or JPEG) and OUT/gt/: a COLMAP model of the scene cameras, z-depth
    maps (depth.zarr), a reference point cloud with normals (points.ply) and scene.json (options,
    frame roles and video order).
    """
    from rich.console import Console

    from merg3r_flow.synth.dataset import generate
    from merg3r_flow.synth.options import make_options

    options = make_options(
        scene=scene,
        trajectory=trajectory,
        num_frames=frames,
        width=width,
        height=height,
        fov_deg=fov,
        shuffle=shuffle,
        distractors=distractors,
        seed=seed,
        image_format=image_format,
        collection=collection,
        texture_size=texture_size,
        texture_tiling=texture_tiling,
        cloud_points=cloud_points,
    )
    summary = generate(options, out, overwrite=overwrite)
    console = Console(highlight=False)
    console.print(
        f"synth: {summary.scene} / {summary.trajectory}: {summary.num_frames} frames"
        f" + {summary.num_distractors} distractors at {summary.width}x{summary.height}"
        f" in {summary.seconds:.1f} s ({summary.frames_per_second:.2f} frames/s);"
        f" {summary.cloud_points} reference points"
    )
    console.print(f"  images: {out / 'images'}")
    console.print(
        f"  ground truth: {out / 'gt'} (COLMAP model, depth.zarr, points.ply, scene.json)"
    )
