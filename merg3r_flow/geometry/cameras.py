"""A set of pinhole cameras in the project's conventions.

Conventions (fixed for the whole project):
- ``cam_from_world`` is the world-to-camera transform ``[R | t]`` (3x4):
  ``x_cam = R @ x_world + t``.
- Camera axes are OpenCV's: x right, y down, z forward.
- Intrinsics ``K`` are in pixels of the stated ``width`` x ``height`` image, with the
  pixel-centre convention of OpenCV (the centre of the top-left pixel is (0, 0)).
  COLMAP files use (0.5, 0.5) for that centre; readers and writers convert.
- Depth is z-depth (the z coordinate in the camera frame), not ray length.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class CameraSet:
    """N cameras with names, poses, intrinsics and image sizes.

    Attributes:
        names: image names, length N, unique.
        cam_from_world: [N, 3, 4] float64 world-to-camera transforms.
        K: [N, 3, 3] float64 intrinsics in pixels of (width, height), OpenCV pixel centres.
        width: [N] int image widths in pixels.
        height: [N] int image heights in pixels.
        distortion: [N, 4] float64 OpenCV (k1, k2, p1, p2); zeros for an ideal pinhole.
    """

    names: tuple[str, ...]
    cam_from_world: np.ndarray
    K: np.ndarray
    width: np.ndarray
    height: np.ndarray
    distortion: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        n = len(self.names)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "cam_from_world", np.asarray(self.cam_from_world, np.float64))
        object.__setattr__(self, "K", np.asarray(self.K, np.float64))
        object.__setattr__(self, "width", np.asarray(self.width, np.int64))
        object.__setattr__(self, "height", np.asarray(self.height, np.int64))
        dist = np.zeros((n, 4)) if self.distortion is None else self.distortion
        object.__setattr__(self, "distortion", np.asarray(dist, np.float64))
        if len(set(self.names)) != n:
            raise ValueError("CameraSet: image names must be unique")
        expected = {
            "cam_from_world": (n, 3, 4),
            "K": (n, 3, 3),
            "width": (n,),
            "height": (n,),
            "distortion": (n, 4),
        }
        for key, shape in expected.items():
            if getattr(self, key).shape != shape:
                raise ValueError(
                    f"CameraSet: {key} has shape {getattr(self, key).shape}, expected {shape}"
                )

    def __len__(self) -> int:
        return len(self.names)

    @property
    def R(self) -> np.ndarray:
        """[N, 3, 3] rotations cam_from_world."""
        return self.cam_from_world[:, :, :3]

    @property
    def t(self) -> np.ndarray:
        """[N, 3] translations cam_from_world."""
        return self.cam_from_world[:, :, 3]

    def centers(self) -> np.ndarray:
        """[N, 3] camera centres in world coordinates: C = -R^T t."""
        return -np.einsum("nji,nj->ni", self.R, self.t)

    def world_from_cam(self) -> np.ndarray:
        """[N, 3, 4] camera-to-world transforms [R^T | C]."""
        Rt = np.transpose(self.R, (0, 2, 1))
        return np.concatenate([Rt, self.centers()[:, :, None]], axis=2)

    def index(self) -> dict[str, int]:
        """Map image name -> row."""
        return {name: i for i, name in enumerate(self.names)}

    def select(self, names: list[str] | tuple[str, ...]) -> CameraSet:
        """The cameras of ``names`` (in that order); KeyError naming a missing image."""
        idx = self.index()
        missing = [n for n in names if n not in idx]
        if missing:
            raise KeyError(f"images not in camera set: {missing[:5]}")
        rows = np.array([idx[n] for n in names], dtype=np.int64)
        return CameraSet(
            names=tuple(names),
            cam_from_world=self.cam_from_world[rows],
            K=self.K[rows],
            width=self.width[rows],
            height=self.height[rows],
            distortion=self.distortion[rows],
        )
