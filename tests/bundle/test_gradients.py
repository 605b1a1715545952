"""Gradients of the bundle-adjustment objective against finite differences (float64)."""

from __future__ import annotations

import numpy as np
import pytest

from merg3r_flow.bundle.adam import prior_penalty
from merg3r_flow.bundle.losses import rho, weighted_mean
from merg3r_flow.bundle.options import BAOptions
from merg3r_flow.bundle.params import GROUPS, BAParameters, Observations
from merg3r_flow.bundle.problem import CameraState
from merg3r_flow.bundle.synthetic import synthetic_problem


def _params(radial: bool):
    import torch

    syn = synthetic_problem(4, 25, k1=0.02 if radial else 0.0, seed=5)
    p = syn.problem
    n = p.num_cameras
    focal = np.stack([p.K[:, 0, 0], p.K[:, 0, 0] if radial else p.K[:, 1, 1]], 1)
    group = np.array([0, 0, 1, 1])  # two intrinsics groups
    state = CameraState(p.cam_from_world, group, focal[:2], p.K[:2, :2, 2], np.full(2, 0.01),
                        p.points)  # fmt: skip
    obs = Observations(p.obs_camera, p.obs_point, p.obs_xy,
                       np.random.default_rng(0).uniform(0.5, 1.5, p.num_observations))  # fmt: skip
    params = BAParameters(state, obs, radial, set(GROUPS), dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():  # away from the start, where some terms vanish
        for v in params.deltas.values():
            v.add_(1e-3 * torch.randn(v.shape, generator=gen, dtype=v.dtype))
    known = torch.as_tensor(np.log(focal * 1.05), dtype=torch.float64)
    return params, known, torch.as_tensor(np.arange(n) // 2)


@pytest.mark.parametrize("radial", [False, True])
@pytest.mark.parametrize("loss", ["power", "huber"])
def test_objective_gradients_match_finite_differences(radial: bool, loss: str) -> None:
    import torch

    params, known, cam_group = _params(radial)
    options = BAOptions(loss=loss, loss_scale=2.0, prior_weight=3.0)
    names = [g for g in GROUPS if radial or g != "distortion"]
    assert set(params.trainable) == set(names)
    for name in names:
        base = params.deltas[name].detach().clone().requires_grad_(True)

        def f(x: torch.Tensor, name: str = name) -> torch.Tensor:
            res = params.residuals({name: x})
            data = weighted_mean(rho((res * res).sum(1), options), params.weight)
            prior = prior_penalty(params, known, cam_group, {name: x})
            return data + options.prior_weight * prior

        assert torch.autograd.gradcheck(f, (base,), eps=1e-6, atol=1e-6, rtol=1e-4), name
        g = torch.autograd.grad(f(base), base)[0]
        assert g.abs().max() > 0, name  # every group moves the objective


@pytest.mark.parametrize("loss", ["power", "squared", "huber", "cauchy"])
def test_losses_have_finite_gradients_down_to_zero(loss: str) -> None:
    import torch

    options = BAOptions(loss=loss, loss_scale=1.5)
    s = torch.tensor([0.0, 1e-12, 0.5, 2.25, 9.0, 1e4], dtype=torch.float64, requires_grad=True)
    values = rho(s, options)
    values.sum().backward()
    assert torch.isfinite(values).all() and torch.isfinite(s.grad).all()
    assert torch.all(torch.diff(values) > 0)  # increasing in the error
    inner = s.detach()[2:].clone().requires_grad_(True)  # away from the kink at 0 of r
    assert torch.autograd.gradcheck(lambda x: rho(x, options), (inner,), eps=1e-7, atol=1e-6)
    if loss in ("huber", "cauchy"):  # quadratic below the scale, like Ceres' loss functions
        small = torch.tensor([0.01], dtype=torch.float64)
        assert float(rho(small, options)) == pytest.approx(0.01, rel=1e-2)
