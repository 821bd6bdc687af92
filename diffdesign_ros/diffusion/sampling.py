"""Samplers over one signature: ``sampler(model, sde, x_1 [B, D], cond, steps) -> x_0 [B, D]``.

The probability-flow ODE of Eq. 7 in the variables ``x-bar = x / sqrt(alpha_t)`` and
``sigma_t = sqrt(1 - alpha_t) / sqrt(alpha_t)`` is ``d x-bar = eps(x, t) d sigma``; one Euler
step in sigma is a deterministic DDIM step (Song, Meng & Ermon 2021). The time grid is uniform
from 1 to 0; the model is never evaluated at t = 0 (the last step lands on the one-step
prediction of Eq. 8). Guidance wraps ``model`` (:mod:`.guidance`) and never edits a sampler.
"""

from __future__ import annotations

import torch

from diffdesign_ros.diffusion.denoiser import Cond, Denoiser
from diffdesign_ros.diffusion.sde import VPSDE, predict_x0


def time_grid(steps: int, dtype=torch.float64) -> torch.Tensor:
    """Return ``steps + 1`` times, uniform from 1 to 0."""
    if isinstance(steps, bool) or int(steps) != steps or int(steps) < 1:
        raise ValueError(f'steps must be an integer >= 1, got {steps!r}')
    return torch.linspace(1.0, 0.0, int(steps) + 1, dtype=dtype)


def ddim_step(model: Denoiser, sde: VPSDE, x_t: torch.Tensor, t: float, t_next: float,
              cond: Cond) -> torch.Tensor:
    """One Euler step of Eq. 7 from ``t`` to ``t_next < t`` for ``x_t [B, D]``."""
    tt = torch.full((len(x_t),), float(t), dtype=x_t.dtype)
    eps = model(x_t, tt, cond)
    if t_next <= 0:
        return predict_x0(sde, x_t, tt, eps)
    tn = torch.tensor(float(t_next), dtype=x_t.dtype)
    a, a_next = sde.alpha(tt[:1]), sde.alpha(tn)
    x_bar = x_t / a.sqrt()
    x_bar = x_bar + eps * (sde.sigma(tn) - sde.sigma(tt[:1]))
    return x_bar * a_next.sqrt()


@torch.no_grad()
def ddim_sample(model: Denoiser, sde: VPSDE, x_1: torch.Tensor, cond: Cond,
                steps: int) -> torch.Tensor:
    """Integrate the probability-flow ODE from ``x_1 [B, D]`` at t = 1 to t = 0 (Eq. 7)."""
    grid = time_grid(steps).tolist()
    x = x_1
    for t, t_next in zip(grid[:-1], grid[1:], strict=True):
        x = ddim_step(model, sde, x, t, t_next, cond)
    return x


@torch.no_grad()
def one_step(model: Denoiser, sde: VPSDE, x_1: torch.Tensor, cond: Cond,
             steps: int = 1) -> torch.Tensor:
    """Decode by the one-step prediction (Eq. 8) from t = 1 (cheap decoder).

    ``steps`` is ignored (the signature is the samplers').
    """
    t = torch.ones(len(x_1), dtype=x_1.dtype)
    return predict_x0(sde, x_1, t, model(x_1, t, cond))

