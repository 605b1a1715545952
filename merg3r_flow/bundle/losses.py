"""Per-observation losses of the bundle adjustment, as functions of the squared pixel error.

With ``s = r^2`` (pixels^2) and ``a = loss_scale`` (pixels), following Ceres' conventions so
that both solvers minimise the same function where they can:

- ``power``: ``(s + eps^2)^(lambda / 2)``, the paper's ``||r||^lambda`` (``lambda = 0.5``)
  smoothed at zero (its gradient ``lambda r (s + eps^2)^(lambda/2 - 1)`` is finite at r = 0);
- ``squared``: ``s``;
- ``huber``: ``s`` for ``s <= a^2``, else ``2 a r - a^2``;
- ``cauchy``: ``a^2 log(1 + s / a^2)``.

The objective is the confidence-weighted mean ``sum_o w_o rho(s_o) / sum_o w_o`` over the kept
observations (``w_o = C_l`` of the observation's track), reduced in float64.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from merg3r_flow.bundle.options import BAOptions

if TYPE_CHECKING:
    import torch

#: pycolmap ``LossFunctionType`` name used by the ceres solver for each loss.
CERES_LOSS: dict[str, str] = {
    "squared": "TRIVIAL",
    "huber": "HUBER",
    "cauchy": "CAUCHY",
    "power": "CAUCHY",  # Ceres has no power loss: the closest heavy-tailed one it offers
}


def _namespace(s: Any) -> Any:
    """numpy or torch, whichever ``s`` belongs to."""
    if isinstance(s, np.ndarray):
        return np
    import torch

    return torch


def rho(s: Any, options: BAOptions) -> Any:
    """Loss [M] of squared pixel errors ``s`` [M] (see the module docstring); numpy arrays or
    torch tensors (differentiable)."""
    xp = _namespace(s)
    if options.loss == "power":
        return (s + options.power_eps**2) ** (options.power / 2.0)
    if options.loss == "squared":
        return s
    a = options.loss_scale
    if options.loss == "huber":
        r = xp.sqrt(xp.maximum(s, xp.full_like(s, a * a)))
        return xp.where(s <= a * a, s, 2.0 * a * r - a * a)
    if options.loss == "cauchy":
        return (a * a) * xp.log1p(s / (a * a))
    raise ValueError(f"unknown loss {options.loss!r}")


def rho_derivative(s: np.ndarray, options: BAOptions) -> np.ndarray:
    """``d rho / d s`` [M] at squared pixel errors ``s`` [M] (numpy): the weight of each
    residual in an iteratively reweighted least-squares step."""
    s = np.asarray(s, np.float64)
    if options.loss == "power":
        return (options.power / 2.0) * (s + options.power_eps**2) ** (options.power / 2.0 - 1.0)
    if options.loss == "squared":
        return np.ones_like(s)
    a = options.loss_scale
    if options.loss == "huber":
        return np.where(s <= a * a, 1.0, a / np.sqrt(np.maximum(s, a * a)))
    if options.loss == "cauchy":
        return 1.0 / (1.0 + s / (a * a))
    raise ValueError(f"unknown loss {options.loss!r}")


def weighted_mean(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """``sum w v / sum w`` accumulated in float64 (a 0-d float64 tensor)."""
    return (values.double() * weights.double()).sum() / weights.double().sum()


def objective(errors_px: np.ndarray, weights: np.ndarray, options: BAOptions) -> float:
    """The data term (weighted mean loss) of given pixel errors [M] and weights [M]."""
    e = np.asarray(errors_px, np.float64)
    w = np.asarray(weights, np.float64)
    if not len(e):
        return 0.0
    return float(np.sum(w * rho(e * e, options)) / np.sum(w))
