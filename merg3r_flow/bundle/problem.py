"""The data of a bundle adjustment: cameras, points, observations, and the optimised state.

Conventions: world frame of the input (align's); ``cam_from_world`` [3, 4] world-to-camera with
OpenCV axes; intrinsics in pixels of each image's original resolution with OpenCV pixel centres
(the centre of the top-left pixel is (0, 0)); SIMPLE_RADIAL distortion ``x_d = x (1 + k1 r^2)``
on normalised image coordinates ``x = X / Z`` (COLMAP's model, ``r^2 = x^2 + y^2``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from merg3r_flow.errors import InputError


@dataclass(frozen=True)
class BAProblem:
    """A bundle-adjustment problem as read from the track and align stages.

    Attributes:
        cam_from_world: [N, 3, 4] float64 initial poses, world frame.
        K: [N, 3, 3] float64 initial intrinsics, original pixels, OpenCV centres.
        k1: [N] float64 initial radial distortion (0 for an ideal pinhole).
        width, height: [N] int64 original image sizes, pixels.
        points: [P, 3] float64 initial track points, world frame.
        point_weight: [P] float64 track confidences C_l (>= 0).
        obs_camera: [M] int64 camera row of each observation (-1: the image has no camera).
        obs_point: [M] int64 point row of each observation.
        obs_xy: [M, 2] float64 observed pixels (original image, OpenCV centres).
        camera_key: [N] int64 physical-camera identity (equal keys: one camera, e.g. the same
            EXIF make, model and focal length), or None (unknown: images of one size are one
            camera); read by ``shared_intrinsics: auto``.
    """

    cam_from_world: np.ndarray
    K: np.ndarray
    k1: np.ndarray
    width: np.ndarray
    height: np.ndarray
    points: np.ndarray
    point_weight: np.ndarray
    obs_camera: np.ndarray
    obs_point: np.ndarray
    obs_xy: np.ndarray
    camera_key: np.ndarray | None = None

    @property
    def num_cameras(self) -> int:
        return int(self.cam_from_world.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_observations(self) -> int:
        return int(self.obs_point.shape[0])

    def validate(self, where: str = "bundle-adjust input") -> None:
        """Shapes, index ranges and finiteness; InputError naming the broken array."""
        n, p, m = self.num_cameras, self.num_points, self.num_observations
        shapes = {
            "cam_from_world": (n, 3, 4), "K": (n, 3, 3), "k1": (n,), "width": (n,),
            "height": (n,), "points": (p, 3), "point_weight": (p,), "obs_camera": (m,),
            "obs_point": (m,), "obs_xy": (m, 2),
        }  # fmt: skip
        for key, shape in shapes.items():
            if np.shape(getattr(self, key)) != shape:
                raise ValueError(f"{where}: {key} has shape {np.shape(getattr(self, key))}")
        for key in ("cam_from_world", "K", "k1", "points", "point_weight", "obs_xy"):
            if not np.all(np.isfinite(getattr(self, key))):
                raise InputError(f"{where}: {key} has non-finite values; rerun the stage that "
                                 "wrote it with --force")  # fmt: skip
        if np.any(self.point_weight < 0):
            raise InputError(f"{where}: negative track confidences")
        if m and (self.obs_point.min() < 0 or self.obs_point.max() >= p):
            raise InputError(f"{where}: observations name tracks that do not exist")
        if m and (self.obs_camera.min() < -1 or self.obs_camera.max() >= n):
            raise ValueError(f"{where}: observation camera rows out of range")
        if np.any(self.K[:, 0, 0] <= 0) or np.any(self.K[:, 1, 1] <= 0):
            raise InputError(f"{where}: non-positive focal lengths")


@dataclass(frozen=True)
class CameraState:
    """Values of every optimised variable, world frame and pixels.

    Attributes:
        cam_from_world: [N, 3, 4] float64 poses.
        group: [N] int64 intrinsics group of each camera (shared intrinsics: all 0).
        focal: [G, 2] float64 (fx, fy) per group; SIMPLE_RADIAL has fx == fy.
        principal: [G, 2] float64 (cx, cy), OpenCV centres.
        k1: [G] float64 radial distortion (0 for PINHOLE).
        points: [P, 3] float64 world points.
    """

    cam_from_world: np.ndarray
    group: np.ndarray
    focal: np.ndarray
    principal: np.ndarray
    k1: np.ndarray
    points: np.ndarray

    @property
    def num_groups(self) -> int:
        return int(self.focal.shape[0])

    def K(self) -> np.ndarray:
        """[N, 3, 3] per-camera intrinsics."""
        n = self.cam_from_world.shape[0]
        K = np.zeros((n, 3, 3))
        K[:, 0, 0] = self.focal[self.group, 0]
        K[:, 1, 1] = self.focal[self.group, 1]
        K[:, 0, 2] = self.principal[self.group, 0]
        K[:, 1, 2] = self.principal[self.group, 1]
        K[:, 2, 2] = 1.0
        return K

    def camera_k1(self) -> np.ndarray:
        """[N] per-camera ``k1``."""
        return self.k1[self.group]

    def centres(self) -> np.ndarray:
        """[N, 3] camera centres ``-R^T t``, world frame."""
        R, t = self.cam_from_world[:, :, :3], self.cam_from_world[:, :, 3]
        return -np.einsum("nji,nj->ni", R, t)

    def subset(self, cameras: np.ndarray, points: np.ndarray) -> tuple[CameraState, np.ndarray]:
        """The state of some cameras (rows) and points (rows), with their groups renumbered
        0..G'-1; also returns the [G'] original group of each new group."""
        groups, new_group = np.unique(self.group[cameras], return_inverse=True)
        sub = CameraState(
            cam_from_world=self.cam_from_world[cameras],
            group=new_group.astype(np.int64),
            focal=self.focal[groups],
            principal=self.principal[groups],
            k1=self.k1[groups],
            points=self.points[points],
        )
        return sub, groups

    def merge(
        self, sub: CameraState, cameras: np.ndarray, points: np.ndarray, groups: np.ndarray
    ) -> CameraState:
        """This state with the rows ``cameras``/``points``/``groups`` replaced by ``sub``."""
        pose = self.cam_from_world.copy()
        pose[cameras] = sub.cam_from_world
        xyz = self.points.copy()
        xyz[points] = sub.points
        focal, principal, k1 = self.focal.copy(), self.principal.copy(), self.k1.copy()
        focal[groups], principal[groups], k1[groups] = sub.focal, sub.principal, sub.k1
        return replace(
            self, cam_from_world=pose, points=xyz, focal=focal, principal=principal, k1=k1
        )


@dataclass(frozen=True)
class KnownIntrinsics:
    """User-supplied intrinsics of every camera of a problem.

    Attributes:
        K: [N, 3, 3] float64 original pixels, OpenCV centres.
        k1: [N] float64 radial distortion.
        source: where they came from (file path or 'exif'), for messages.
    """

    K: np.ndarray
    k1: np.ndarray
    source: str


@dataclass(frozen=True)
class Normalisation:
    """Similarity of the normalised frame: ``x_norm = (x_world - centre) / scale``.

    Attributes:
        centre: [3] centroid of the camera centres, world frame.
        scale: median distance of the camera centres to ``centre`` (world units).
    """

    centre: np.ndarray
    scale: float

    @staticmethod
    def fit(centres: np.ndarray, points: np.ndarray) -> Normalisation:
        """Centroid of the camera centres and their median distance to it; when the cameras
        (nearly) coincide, the median distance of the points to it; 1 when both vanish."""
        c = np.mean(centres, axis=0) if len(centres) else np.zeros(3)
        for xyz in (centres, points):
            if len(xyz):
                s = float(np.median(np.linalg.norm(xyz - c, axis=1)))
                if s > 1e-9 * max(1.0, float(np.abs(c).max())):
                    return Normalisation(c, s)
        return Normalisation(c, 1.0)

    def to_norm(self, xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz, np.float64) - self.centre) / self.scale

    def to_world(self, xyz: np.ndarray) -> np.ndarray:
        return np.asarray(xyz, np.float64) * self.scale + self.centre
