"""The paper's global bundle adjustment: Adam on all parameters, cosine-annealed learning rate.

Minimises ``sum_o w_o rho(|r_o|^2) / sum_o w_o (+ prior_weight * mean_i mean_xy (log f_i -
log f_known_i)^2)`` (see :mod:`merg3r_flow.bundle.losses`) over the deltas of
:mod:`merg3r_flow.bundle.params`. The optimiser sees the sum over observations (the mean times
their count, so per-parameter gradients stay well above Adam's epsilon however many
observations there are); the history reports the mean.

Memory: the autograd graph of the residuals holds about 200 bytes per observation, so the data
term is evaluated and back-propagated in blocks of :data:`OBSERVATIONS_PER_BLOCK` observations
(the gradients accumulate; one block, the whole problem, below it): the graph then stays
bounded whatever the number of observations.

History: one row every ``log_every`` steps and one after the last; row ``i`` is the state after
``i`` steps (row 0: the start), with the learning rate of step ``i`` (0 after the last step of a
cosine schedule).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from merg3r_flow.bundle.losses import rho
from merg3r_flow.bundle.options import BAOptions
from merg3r_flow.bundle.params import BAParameters, Observations
from merg3r_flow.bundle.problem import CameraState
from merg3r_flow.errors import InputError, option_hint

if TYPE_CHECKING:
    import torch

#: observations whose residuals one autograd graph holds at a time (about 200 MB)
OBSERVATIONS_PER_BLOCK = 1 << 20


@dataclass(frozen=True)
class SolveOutput:
    """What a solver returns.

    Attributes:
        state: the refined state (world frame).
        history: rows of :class:`~merg3r_flow.schemas.bundle.BAHistoryRow` as dicts.
        iterations: steps taken.
        device: the device that computed.
        info: solver details for the stage summary.
    """

    state: CameraState
    history: list[dict[str, Any]]
    iterations: int
    device: str
    info: dict[str, Any]


def trainable_groups(options: BAOptions, fixed_intrinsics: bool) -> set[str]:
    """The parameter groups the options refine."""
    names = {"rotation", "centre", "points"}
    if not fixed_intrinsics:
        if options.refine_focal:
            names.add("focal")
        if options.refine_principal_point:
            names.add("principal")
        if options.refine_distortion and options.camera_model == "SIMPLE_RADIAL":
            names.add("distortion")
    return names


def learning_rate(options: BAOptions, step: int) -> float:
    """The learning rate of step ``step`` (0-based) of the schedule."""
    if options.schedule == "constant":
        return options.lr
    return 0.5 * options.lr * (1.0 + math.cos(math.pi * step / options.max_iterations))


def prior_penalty(
    params: BAParameters,
    known_log_focal: torch.Tensor,
    camera_group: torch.Tensor,
    deltas: dict[str, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Mean over cameras and axes of ``(log f_group - log f_known)^2`` (a 0-d tensor).

    Args:
        params: the parameters; ``deltas`` replace some of their current deltas.
        known_log_focal: [N, 2] log of the known (fx, fy) per camera.
        camera_group: [N] intrinsics group per camera.
    """
    lf = params.log_focal(deltas)[camera_group]
    return ((lf - known_log_focal) ** 2).double().mean()


class Adam:
    """Adam (Kingma and Ba) on a list of leaf tensors, the update of ``torch.optim.Adam``
    without weight decay or amsgrad, written out: importing ``torch.optim`` pulls in
    ``torch._dynamo``, about 2.5 s of a 2-core CPU run.

    Args:
        params: tensors with ``requires_grad``.
        betas: decay of the first and second moment estimates.
        eps: added to the square root of the second moment.
    """

    def __init__(
        self, params: list[Any], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
    ) -> None:
        import torch

        self.params = params
        self.betas, self.eps = betas, eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = 0

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def step(self, lr: float) -> None:
        """One update with learning rate ``lr`` (parameters without a gradient are skipped)."""
        import torch

        b1, b2 = self.betas
        self.t += 1
        correction1 = 1.0 - b1**self.t
        correction2_sqrt = math.sqrt(1.0 - b2**self.t)
        with torch.no_grad():
            for p, m, v in zip(self.params, self.m, self.v, strict=True):
                if p.grad is None:
                    continue
                g = p.grad
                m.mul_(b1).add_(g, alpha=1.0 - b1)
                v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
                denom = (v.sqrt() / correction2_sqrt).add_(self.eps)
                p.addcdiv_(m, denom, value=-lr / correction1)


def solve_adam(
    state: CameraState,
    obs: Observations,
    options: BAOptions,
    *,
    fixed_intrinsics: bool = False,
    known_focal: np.ndarray | None = None,
    device: str = "cpu",
    dtype: torch.dtype | None = None,
) -> SolveOutput:
    """Run Adam on a (sub)problem.

    Args:
        state: the initial state; every camera and point must have observations.
        obs: the kept observations.
        options: the solver options (``iterations``, ``lr``, ``schedule``, loss, refinement).
        fixed_intrinsics: no intrinsic parameter is refined (known intrinsics, mode fixed).
        known_focal: [N, 2] known (fx, fy) per camera for the log-focal prior, or None.
        device: torch device.
        dtype: compute precision (float32 by default).

    Raises:
        InputError: the objective became non-finite (divergence).
    """
    import torch

    params = BAParameters(
        state, obs, options.camera_model == "SIMPLE_RADIAL",
        trainable_groups(options, fixed_intrinsics), device, dtype,
        square_pixels=options.square_pixels,
    )  # fmt: skip
    m = len(obs)
    prior = None
    if known_focal is not None and "focal" in params.trainable:
        prior = (
            torch.as_tensor(np.log(known_focal), dtype=params.dtype, device=params.device),
            torch.as_tensor(state.group, dtype=torch.int64, device=params.device),
        )
    opt = Adam(list(params.parameters())) if params.trainable else None
    history: list[dict[str, Any]] = []

    step_rows = OBSERVATIONS_PER_BLOCK
    blocks = [slice(a, min(a + step_rows, m)) for a in range(0, m, step_rows)] or [slice(0, 0)]
    total_weight = params.weight.double().sum()

    def evaluate(backward: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(loss, [M] squared errors), both detached; with ``backward`` the gradient of the
        optimised sum (loss times M) is accumulated block by block on the way."""
        parts, errors = [], []
        for rows in blocks:
            res = params.residuals(rows=rows)
            s = (res * res).sum(dim=1)
            part = (rho(s, options).double() * params.weight[rows].double()).sum() / total_weight
            if backward:
                (part * m).backward()
            parts.append(part.detach())
            errors.append(s.detach())
        loss = torch.stack(parts).sum() if len(parts) > 1 else parts[0]
        if prior is not None:
            penalty = options.prior_weight * prior_penalty(params, *prior)
            if backward:
                (penalty * m).backward()
            loss = loss + penalty.detach()
        return loss, torch.cat(errors) if len(errors) > 1 else errors[0]

    def log(step: int, loss: torch.Tensor, s: torch.Tensor, lr: float) -> None:
        with torch.no_grad():
            e = torch.sqrt(s.double())
            history.append({
                "iteration": step, "loss": float(loss), "learning_rate": lr,
                "mean_error": float(e.mean()), "median_error": float(e.median()),
            })  # fmt: skip

    def check(step: int, loss: torch.Tensor) -> None:
        if not torch.isfinite(loss):
            raise InputError(
                f"bundle adjustment diverged (non-finite objective at step {step}); pass "
                f"{option_hint('bundle-adjust', 'lr', options.lr / 10)} or "
                f"{option_hint('bundle-adjust', 'prefilter_px', 20)}, or check the input tracks"
            )

    from merg3r_flow.progress import progress_bar

    total = options.max_iterations if opt is not None else 0
    with progress_bar("bundle adjustment", total, "steps") as update:
        for step in range(total):
            lr = learning_rate(options, step)
            opt.zero_grad()  # type: ignore[union-attr]
            loss, s = evaluate(backward=True)
            if step % options.log_every == 0:
                check(step, loss)
                log(step, loss, s, lr)
            opt.step(lr)  # type: ignore[union-attr]
            update(step + 1, total)
    steps = options.max_iterations if opt is not None else 0
    with torch.no_grad():
        loss, s = evaluate()
    check(steps, loss)
    log(steps, loss, s, learning_rate(options, steps) if steps else options.lr)
    out = params.state()
    for key in ("cam_from_world", "points", "focal", "principal", "k1"):
        if not np.all(np.isfinite(getattr(out, key))):
            raise InputError("bundle adjustment diverged (non-finite parameters); lower --lr")
    return SolveOutput(
        state=out,
        history=history,
        iterations=steps,
        device=str(params.device),
        info={"trainable": params.trainable, "normalisation_scale": params.norm.scale},
    )
