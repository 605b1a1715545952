"""The parameterisation of the gradient-descent bundle adjustment.

The scene is normalised (:class:`~merg3r_flow.bundle.problem.Normalisation`: centred on the
camera centroid, scaled so the median camera-to-centroid distance is 1) and every variable is a
delta from its initial value, kept at float64 on the host:

- rotation ``R = exp([w]_x) R0`` with ``w`` [N, 3] radians (no singularity near the start);
- camera centre ``C = C0 + dC`` [N, 3] (the pose is ``x_cam = R (X - C)``, so a rotation step
  does not move the centre);
- points ``X = X0 + dX`` [P, 3];
- focal ``f = f0 exp(u)`` per intrinsics group, ``u`` [G, 2] (fx, fy) for PINHOLE, [G, 1] for
  PINHOLE with square pixels (one scale of both) and for
  SIMPLE_RADIAL;
- principal point ``c = c0 + f0 v`` [G, 2] (``v`` in focal lengths, i.e. radians of view);
- distortion ``k1 = k1_0 + dk`` [G].

Steps of 1e-3 in any of them move a projection by about 1e-3 focal lengths, so one learning
rate fits all. Compute runs in ``dtype`` (float32 by default) on ``device``; observations are
gathered per observation (memory is linear in their number, no padding); the pixel residual is
formed against observations centred on their group's initial principal point (float64 before
the cast) to keep float32 precision.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from merg3r_flow.bundle.problem import CameraState, Normalisation
from merg3r_flow.bundle.projection import project_torch
from merg3r_flow.geometry.rotations_torch import so3_exp_torch

if TYPE_CHECKING:
    import torch

#: names of the parameter groups, in the order of :meth:`BAParameters.values`.
GROUPS: tuple[str, ...] = ("rotation", "centre", "points", "focal", "principal", "distortion")


@dataclass(frozen=True)
class Observations:
    """The kept observations of a (sub)problem.

    Attributes:
        camera: [M] int64 camera row; point: [M] int64 point row.
        xy: [M, 2] float64 observed pixels (OpenCV centres).
        weight: [M] float64 weight (the track confidence, or 1).
    """

    camera: np.ndarray
    point: np.ndarray
    xy: np.ndarray
    weight: np.ndarray

    def __len__(self) -> int:
        return int(self.point.shape[0])


class BAParameters:
    """Fixed initial values, trainable deltas and the residual function of one problem.

    Args:
        state: the initial state (world frame).
        obs: the observations.
        radial: SIMPLE_RADIAL (one focal and k1 per group) rather than PINHOLE.
        square_pixels: PINHOLE with one focal delta per group (fx / fy keep their ratio).
        trainable: the names of :data:`GROUPS` to optimise.
        device, dtype: where and in which precision to compute.
    """

    def __init__(
        self,
        state: CameraState,
        obs: Observations,
        radial: bool,
        trainable: set[str],
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        square_pixels: bool = False,
    ) -> None:
        import torch

        self.dtype = dtype or torch.float32
        self.device = torch.device(device)
        self.radial = radial
        self.state0 = state
        R0 = state.cam_from_world[:, :, :3]
        self.norm = Normalisation.fit(state.centres(), state.points)
        self.R0 = R0.copy()
        self.C0 = self.norm.to_norm(state.centres())
        self.X0 = self.norm.to_norm(state.points)
        self.f0 = state.focal[:, :1].copy() if radial else state.focal.copy()
        self.c0 = state.principal.copy()
        self.k0 = state.k1.copy() if radial else np.zeros_like(state.k1)
        g = len(self.f0)

        def t(a: np.ndarray, dt: torch.dtype | None = None) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dt or self.dtype,
                                   device=self.device)  # fmt: skip

        self._R0, self._C0, self._X0 = t(self.R0), t(self.C0), t(self.X0)
        self._f0, self._k0 = t(self.f0), t(self.k0)
        self.camera = t(obs.camera, torch.int64)
        self.point = t(obs.point, torch.int64)
        obs_group = state.group[obs.camera]
        self.obs_group = t(obs_group, torch.int64)
        self.xy_c = t(obs.xy - self.c0[obs_group])
        self.weight = t(obs.weight / max(float(np.mean(obs.weight)), 1e-300))
        shapes = {
            "rotation": (len(self.R0), 3), "centre": (len(self.C0), 3),
            "points": (len(self.X0), 3), "focal": (g, 1 if square_pixels else self.f0.shape[1]),
            "principal": (g, 2),
            "distortion": (g,),
        }  # fmt: skip
        unknown = set(trainable) - set(GROUPS)
        if unknown:
            raise ValueError(f"unknown parameter groups {sorted(unknown)}")
        if not radial:
            trainable = set(trainable) - {"distortion"}
        self.trainable = [name for name in GROUPS if name in trainable]
        self.deltas: dict[str, torch.Tensor] = {
            name: torch.zeros(shape, dtype=self.dtype, device=self.device,
                              requires_grad=name in self.trainable)
            for name, shape in shapes.items()
        }  # fmt: skip

    def parameters(self) -> list[torch.Tensor]:
        """The trainable delta tensors (for the optimiser)."""
        return [self.deltas[name] for name in self.trainable]

    def residuals(
        self, deltas: dict[str, torch.Tensor] | None = None, rows: slice | None = None
    ) -> torch.Tensor:
        """[M, 2] pixel residuals ``pi(X) - y`` of every observation (of ``rows`` only: [b - a,
        2] for ``slice(a, b)``, so that a large problem's graph is built a block at a time).

        Args:
            deltas: replacements for some of the current deltas (gradient checks).
            rows: a contiguous block of observations (None: all).
        """
        import torch

        v = dict(self.deltas)
        v.update(deltas or {})
        R = so3_exp_torch(v["rotation"]) @ self._R0  # [N, 3, 3]
        C = self._C0 + v["centre"]
        X = self._X0 + v["points"]
        block = slice(None) if rows is None else rows
        cam, g, point = self.camera[block], self.obs_group[block], self.point[block]
        xy_c = self.xy_c[block]
        x_cam = (R[cam] @ (X[point] - C[cam]).unsqueeze(-1)).squeeze(-1)
        f = self._f0 * torch.exp(v["focal"])  # [G, 1 or 2]
        fo = f[g]
        k1 = (self._k0 + v["distortion"])[g] if self.radial else None
        u, w = project_torch(x_cam, fo[:, 0], fo[:, -1], k1)
        offset = (self._f0 * v["principal"])[g]  # [M, 2]: principal-point shift, pixels
        res_x = u + offset[:, 0] - xy_c[:, 0]
        res_y = w + offset[:, 1] - xy_c[:, 1]
        return torch.stack((res_x, res_y), dim=1)

    def log_focal(self, deltas: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """[G, 2] log focal lengths (fx, fy) of the groups (SIMPLE_RADIAL: fx == fy)."""
        import torch

        v = dict(self.deltas)
        v.update(deltas or {})
        lf = torch.as_tensor(np.log(self.f0), dtype=v["focal"].dtype, device=v["focal"].device)
        out = v["focal"] + lf  # square pixels: [G, 1] + [G, 2]
        return out.expand(-1, 2) if self.radial else out

    def state(self) -> CameraState:
        """The current values in the world frame, float64."""
        import torch

        with torch.no_grad():
            d = {k: v.detach().to("cpu", torch.float64) for k, v in self.deltas.items()}
            R = (so3_exp_torch(d["rotation"]) @ torch.as_tensor(self.R0)).numpy()
        C = self.norm.to_world(self.C0 + d["centre"].numpy())
        t = -np.einsum("nij,nj->ni", R, C)
        f = self.f0 * np.exp(d["focal"].numpy())
        focal = np.repeat(f, 2, axis=1) if self.radial else f
        return CameraState(
            cam_from_world=np.concatenate([R, t[:, :, None]], axis=2),
            group=self.state0.group.copy(),
            focal=focal,
            principal=self.c0 + self.f0 * d["principal"].numpy(),
            k1=self.k0 + d["distortion"].numpy() if self.radial else np.zeros(len(self.f0)),
            points=self.norm.to_world(self.X0 + d["points"].numpy()),
        )
