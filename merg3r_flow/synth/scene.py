"""The scene container and its builder.

A ``Scene`` is a set of primitive batches (world frame: metres, z up), the texture mapping of
every surface, whether missed rays see a sky, and the camera-path parameters its trajectories
use. ``SceneBuilder`` allocates one unique texture per large surface while the scene is built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from merg3r_flow.synth.primitives import Boxes, Cylinders, Rects, Spheres
from merg3r_flow.synth.textures import SurfaceMaps, make_texture, mip_pyramid


@dataclass(frozen=True)
class PathSpec:
    """Where cameras may go in a scene (all in world metres, z up).

    Attributes:
        orbit_center: [3] point the orbit circles and looks at.
        orbit_radius: orbit radius (m).
        orbit_height: (low, high) camera heights; the orbit oscillates between them.
        orbit_arc: (start, end) azimuth in radians; a full turn is a closed loop, a partial arc
            is travelled out and back.
        walk_waypoints: [W, 3] control points of the walk (camera centres).
        walk_closed: whether the walk returns to its start (a loop).
        walk_look: None to look along the path, or a [3] world direction to look towards.
        walk_yaw_deg: amplitude of the sideways head sway along the walk.
        random_lo, random_hi: [3] box of allowed random camera centres.
        target_lo, target_hi: [3] box of random look-at targets.
        margin: minimal distance (m) from a camera centre to any solid.
    """

    orbit_center: np.ndarray
    orbit_radius: float
    orbit_height: tuple[float, float]
    orbit_arc: tuple[float, float]
    walk_waypoints: np.ndarray
    walk_closed: bool
    walk_look: np.ndarray | None
    walk_yaw_deg: float
    random_lo: np.ndarray
    random_hi: np.ndarray
    target_lo: np.ndarray
    target_hi: np.ndarray
    margin: float = 0.3


@dataclass(frozen=True)
class Scene:
    """A renderable scene with exact geometry.

    Attributes:
        name: scene kind ("room", "turntable", "house", "facade").
        rects, boxes, spheres, cylinders: primitive batches.
        maps: texture mapping of every surface id.
        sky: True if rays that hit nothing see a sky (outdoor scene); depth there is 0.
        path: camera-path parameters.
        natural_trajectory: the trajectory kind that suits the scene.
        lights: [L, 3] unit light directions (world), view-independent two-sided lambertian.
    """

    name: str
    rects: Rects
    boxes: Boxes
    spheres: Spheres
    cylinders: Cylinders
    maps: SurfaceMaps
    sky: bool
    path: PathSpec
    natural_trajectory: str
    lights: np.ndarray

    def batches(self) -> tuple[Rects | Boxes | Spheres | Cylinders, ...]:
        """The primitive batches in a fixed order (index = hit kind - 1)."""
        return (self.rects, self.boxes, self.spheres, self.cylinders)

    def solid_contains(self, points: np.ndarray, margin: float) -> np.ndarray:
        """[P] bool: points inside or within ``margin`` of a solid (box, sphere, cylinder)."""
        return (
            self.boxes.contains(points, margin)
            | self.spheres.contains(points, margin)
            | self.cylinders.contains(points, margin)
        )

    def total_area(self) -> float:
        """Sum of all primitive areas in m^2."""
        return float(sum(b.areas().sum() for b in self.batches() if len(b)))


def yaw_matrix(yaw: float) -> np.ndarray:
    """[3, 3] rotation about world z by ``yaw`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class SceneBuilder:
    """Collects primitives and gives every large surface its own texture.

    Args:
        rng: random generator (the scene's stream).
        texture_size: side of texture images in texels.
        texels_per_metre: default (low, high) range of texture scales.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        texture_size: int = 512,
        texels_per_metre: tuple[float, float] = (150.0, 320.0),
    ) -> None:
        self.rng = rng
        self.texture_size = texture_size
        self.default_scale = texels_per_metre
        self._images: list[np.ndarray] = []
        self._surf: list[tuple[int, float, float, float, float]] = []
        self._rects: list[tuple[np.ndarray, ...]] = []
        self._boxes: list[tuple[np.ndarray, ...]] = []
        self._spheres: list[tuple[np.ndarray, ...]] = []
        self._cyls: list[tuple[np.ndarray, ...]] = []

    def new_image(self) -> int:
        """Generate a new unique texture image; returns its index."""
        self._images.append(make_texture(self.rng, self.texture_size))
        return len(self._images) - 1

    def new_surface(
        self, image: int | None = None, scale: tuple[float, float] | None = None
    ) -> int:
        """A surface id with its own mapping (scale, angle, offset) onto ``image`` (new if None)."""
        img = self.new_image() if image is None else image
        lo, hi = scale or self.default_scale
        s = float(self.rng.uniform(lo, hi))
        ang = float(self.rng.uniform(-np.pi, np.pi))
        ox, oy = self.rng.uniform(0.0, 2.0 * self.texture_size, 2)
        self._surf.append((img, s, ang, float(ox), float(oy)))
        return len(self._surf) - 1

    def rect(
        self,
        center: np.ndarray | list[float],
        u: np.ndarray | list[float],
        v: np.ndarray | list[float],
        half_u: float,
        half_v: float,
        scale: tuple[float, float] | None = None,
    ) -> None:
        """Add a rectangle; its front normal is ``u x v`` (u, v orthonormal)."""
        self._rects.append(
            (
                np.asarray(center, float),
                np.asarray(u, float),
                np.asarray(v, float),
                np.array([half_u, half_v], float),
                np.array(self.new_surface(scale=scale)),
            )
        )

    def box(
        self,
        center: np.ndarray | list[float],
        half: np.ndarray | list[float],
        yaw: float = 0.0,
        scale: tuple[float, float] | None = None,
        big_face: float = 0.4,
    ) -> None:
        """Add a solid box turned by ``yaw`` about z; faces >= ``big_face`` m^2 get own images."""
        h = np.asarray(half, float)
        shared: int | None = None
        surfaces = []
        for face in range(6):
            axis = face // 2
            area = 4.0 * h[(axis + 1) % 3] * h[(axis + 2) % 3]
            if area >= big_face:
                surfaces.append(self.new_surface(scale=scale))
            else:
                if shared is None:
                    shared = self.new_image()
                surfaces.append(self.new_surface(shared, scale=scale))
        self._boxes.append((np.asarray(center, float), yaw_matrix(yaw), h, np.array(surfaces)))

    def sphere(
        self,
        center: np.ndarray | list[float],
        radius: float,
        scale: tuple[float, float] | None = None,
    ) -> None:
        """Add a solid sphere with a random texture orientation."""
        q, _ = np.linalg.qr(self.rng.standard_normal((3, 3)))
        self._spheres.append(
            (
                np.asarray(center, float),
                np.array(radius, float),
                q,
                np.array(self.new_surface(scale=scale)),
            )
        )

    def cylinder(
        self,
        center: np.ndarray | list[float],
        radius: float,
        half_height: float,
        Q: np.ndarray | None = None,
        scale: tuple[float, float] | None = None,
    ) -> None:
        """Add a solid capped cylinder along ``Q``'s third column (vertical by default)."""
        side = self.new_surface(scale=scale)
        caps = self.new_image()
        surfaces = np.array([side, self.new_surface(caps, scale), self.new_surface(caps, scale)])
        q = (
            yaw_matrix(float(self.rng.uniform(-np.pi, np.pi)))
            if Q is None
            else np.asarray(Q, float)
        )
        self._cyls.append(
            (
                np.asarray(center, float),
                q,
                np.array(radius, float),
                np.array(half_height, float),
                surfaces,
            )
        )

    def build(self, name: str, sky: bool, path: PathSpec, natural_trajectory: str) -> Scene:
        """Freeze the collected primitives into a ``Scene``."""

        def stack(
            items: list[tuple[np.ndarray, ...]], i: int, shape: tuple[int, ...]
        ) -> np.ndarray:
            if not items:
                return np.zeros((0, *shape))
            return np.stack([it[i] for it in items])

        rects = Rects(
            center=stack(self._rects, 0, (3,)),
            u=stack(self._rects, 1, (3,)),
            v=stack(self._rects, 2, (3,)),
            half=stack(self._rects, 3, (2,)),
            surface=stack(self._rects, 4, ()).astype(np.int64),
        )
        boxes = Boxes(
            center=stack(self._boxes, 0, (3,)),
            Q=stack(self._boxes, 1, (3, 3)),
            half=stack(self._boxes, 2, (3,)),
            surface=stack(self._boxes, 3, (6,)).astype(np.int64),
        )
        spheres = Spheres(
            center=stack(self._spheres, 0, (3,)),
            radius=stack(self._spheres, 1, ()),
            Q=stack(self._spheres, 2, (3, 3)),
            surface=stack(self._spheres, 3, ()).astype(np.int64),
        )
        cylinders = Cylinders(
            center=stack(self._cyls, 0, (3,)),
            Q=stack(self._cyls, 1, (3, 3)),
            radius=stack(self._cyls, 2, ()),
            half_height=stack(self._cyls, 3, ()),
            surface=stack(self._cyls, 4, (3,)).astype(np.int64),
        )
        surf = np.array(self._surf, dtype=np.float64)
        maps = SurfaceMaps(
            levels=mip_pyramid(np.stack(self._images)),
            image_of=surf[:, 0].astype(np.int64),
            texels_per_metre=surf[:, 1].astype(np.float32),
            cos_sin=np.stack([np.cos(surf[:, 2]), np.sin(surf[:, 2])], axis=1).astype(np.float32),
            offset=surf[:, 3:5].astype(np.float32),
        )
        lights = np.array([[0.3, -0.5, 0.8], [-0.6, 0.45, 0.3]])
        lights /= np.linalg.norm(lights, axis=1, keepdims=True)
        return Scene(
            name, rects, boxes, spheres, cylinders, maps, sky, path, natural_trajectory, lights
        )
