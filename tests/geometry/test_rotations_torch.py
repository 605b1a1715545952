"""The torch SO(3) primitives of :mod:`merg3r_flow.geometry.rotations_torch`: they agree with
the numpy owner and stay differentiable at the identity."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from merg3r_flow.geometry.rotations import skew, so3_exp


def test_exp_matches_numpy_and_is_smooth_at_zero() -> None:
    import torch

    from merg3r_flow.geometry.rotations_torch import so3_exp_torch

    rng = np.random.default_rng(1)
    w = np.concatenate([rng.normal(size=(20, 3)), 1e-6 * rng.normal(size=(5, 3)), np.zeros((1, 3))])
    R = so3_exp_torch(torch.as_tensor(w)).numpy()
    np.testing.assert_allclose(R, so3_exp(w), atol=1e-12)
    w32 = so3_exp_torch(torch.as_tensor(w, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(w32, R, atol=2e-6)
    z = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    (so3_exp_torch(z) * torch.arange(9.0, dtype=torch.float64).reshape(3, 3)).sum().backward()
    assert torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0


def test_gradient_at_zero_is_the_generators() -> None:
    """d exp(w) / d w_k at w = 0 is the generator skew(e_k); near 0 (the Taylor branch) the
    gradient matches central differences."""
    import torch

    from merg3r_flow.geometry.rotations_torch import so3_exp_torch

    z = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(so3_exp_torch, z)  # [3, 3, 3]
    for k in range(3):
        np.testing.assert_allclose(jac[..., k].numpy(), skew(np.eye(3)[k]), atol=1e-15)
    w0 = torch.tensor([3e-5, -2e-5, 1e-5], dtype=torch.float64)  # |w|^2 < 1e-8: Taylor branch
    jac = torch.autograd.functional.jacobian(so3_exp_torch, w0).numpy()
    h = 1e-7
    for k in range(3):
        e = np.eye(3)[k] * h
        fd = (so3_exp(w0.numpy() + e) - so3_exp(w0.numpy() - e)) / (2 * h)
        np.testing.assert_allclose(jac[..., k], fd, atol=1e-8)


def test_skew_matches_numpy() -> None:
    import torch

    from merg3r_flow.geometry.rotations_torch import skew_torch

    v = np.random.default_rng(3).normal(size=(2, 4, 3))
    np.testing.assert_array_equal(skew_torch(torch.as_tensor(v)).numpy(), skew(v))


def test_importing_the_rotations_does_not_import_torch() -> None:
    code = (
        "import sys\n"
        "import merg3r_flow.geometry.rotations, merg3r_flow.geometry.rotations_torch\n"
        "import merg3r_flow.bundle.projection\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
