"""Options and summary of the synthetic dataset generator (``merg3r synth``)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from merg3r_flow.errors import ConfigError

SceneName = Literal["room", "turntable", "house", "facade"]
TrajectoryName = Literal["orbit", "walk", "random"]
TextureTiling = Literal["cells", "mirrored"]


class SynthOptions(BaseModel):
    """What to render. Scene units are metres; the world frame is z up.

    Attributes:
        scene: which scene to build.
        trajectory: camera path; None uses the scene's natural one (room/turntable: orbit,
            house/facade: walk).
        num_frames: scene frames N (10..10000).
        width, height: image size in pixels.
        fov_deg: horizontal field of view; PINHOLE intrinsics with fx = fy and the principal
            point at the image centre ((W - 1) / 2, (H - 1) / 2 in OpenCV pixel centres).
        shuffle: give images names whose numbers are a random permutation of the video index.
        distractors: frames of a different scene inserted at random video positions.
        seed: random seed; the same options give byte-identical datasets.
        image_format: png (lossless) or jpg (quality 95).
        antialias: supersample pixels on geometric edges.
        texture_size: side of the texture images in texels (power of two; smaller is faster).
        texture_tiling: ``cells`` or ``mirrored`` repetition of textures on large surfaces.
        cloud_points: candidate surface samples for the reference cloud (only those seen by a
            scene camera are kept).
        collection: ``video`` (one camera for all frames) or ``internet``: photos of a
            landmark by many people, random viewpoints (the default trajectory becomes
            ``random``) with per-frame image sizes, aspect ratios, focal lengths, EXIF camera
            models, exposure and occluders (see :mod:`merg3r_flow.synth.collection`); ``width``
            x ``height`` bounds the longest side and ``fov_deg`` is unused.
    """

    model_config = ConfigDict(extra="forbid")

    scene: SceneName = "room"
    trajectory: TrajectoryName | None = None
    num_frames: int = Field(60, ge=10, le=10000)
    width: int = Field(320, ge=16, le=4096)
    height: int = Field(240, ge=16, le=4096)
    fov_deg: float = Field(60.0, gt=10.0, lt=150.0)
    shuffle: bool = True
    distractors: int = Field(0, ge=0, le=10000)
    seed: int = Field(0, ge=0)
    image_format: Literal["png", "jpg"] = "png"
    antialias: bool = True
    texture_size: int = Field(512, ge=32, le=2048)
    texture_tiling: TextureTiling = Field(
        "cells",
        description="how a texture covers a surface larger than one period: cells at their "
        "own offsets (no symmetry), or mirrored repetition (renders before 5be7a13: 180-degree "
        "symmetric about every fold crossing, so a camera facing a wall can be registered "
        "upside down)",
    )
    cloud_points: int = Field(200_000, ge=1000, le=5_000_000)
    collection: Literal["video", "internet"] = "video"

    @field_validator("texture_size")
    @classmethod
    def _power_of_two(cls, value: int) -> int:
        if value & (value - 1):
            raise ValueError("must be a power of two (e.g. 256 or 512)")
        return value

    def resolved_trajectory(self) -> TrajectoryName:
        """The trajectory actually used (the scene's natural one when ``trajectory`` is None)."""
        if self.trajectory is not None:
            return self.trajectory
        if self.collection == "internet":
            return "random"
        return "walk" if self.scene in ("house", "facade") else "orbit"

    def intrinsics(self) -> np.ndarray:
        """[3, 3] K in pixels of (width, height), OpenCV pixel centres."""
        from merg3r_flow.synth.collection import pinhole

        return pinhole(self.width, self.height, self.fov_deg)


def make_options(**values: object) -> SynthOptions:
    """``SynthOptions(**values)``, with validation failures as a one-line ``ConfigError``."""
    try:
        return SynthOptions(**values)  # type: ignore[arg-type]
    except ValidationError as exc:
        parts = []
        for err in exc.errors():
            name = ".".join(str(p) for p in err["loc"]) or "options"
            parts.append(f"{name}={err.get('input')!r}: {err['msg']}")
        raise ConfigError("invalid synth option " + "; ".join(parts)) from None


class SynthSummary(BaseModel):
    """What ``generate`` wrote."""

    model_config = ConfigDict(extra="forbid")

    out_dir: Path
    scene: str
    trajectory: str
    num_frames: int
    num_distractors: int
    width: int
    height: int
    cloud_points: int
    seconds: float
    frames_per_second: float
