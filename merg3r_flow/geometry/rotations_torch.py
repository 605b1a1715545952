"""The SO(3) primitives in torch, gradient-safe (the bundle adjustment's rotations).

The torch counterpart of :mod:`merg3r_flow.geometry.rotations` (the numpy owner): batched over
leading axes, any float dtype and device, differentiable everywhere including the identity.
torch is imported inside the functions, so importing this module does not import it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch


def skew_torch(v: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] cross-product matrices of [..., 3] vectors."""
    import torch

    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*v.shape[:-1], 3, 3)


def so3_exp_torch(omega: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotations ``exp([omega]_x)`` of axis-angle vectors [..., 3] (radians).

    Rodrigues' formula with ``sin(t) / t`` and ``(1 - cos t) / t^2 = sinc(t/2)^2 / 2`` (no
    cancellation in float32), and their Taylor series near 0, so values and gradients are
    smooth everywhere, including ``omega = 0``.
    """
    import torch

    t2 = (omega * omega).sum(-1)[..., None, None]
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
    half = torch.sin(t / 2.0) / (t / 2.0)
    b = torch.where(small, 0.5 - t2 / 24.0, 0.5 * half * half)
    W = skew_torch(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(W)
    return eye + a * W + b * (W @ W)
