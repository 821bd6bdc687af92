"""Samplers over one signature: ``sampler(model, sde, x_1 [B, D], cond, steps) -> x_0 [B, D]``.

The probability-flow ODE of Eq. 7 in the variables ``x-bar = x / sqrt(alpha_t)`` and
``sigma_t = sqrt(1 - alpha_t) / sqrt(alpha_t)`` is ``d x-bar = eps(x, t) d sigma``; one Euler
step in sigma is a deterministic DDIM step (Song, Meng & Ermon 2021). The time grid is uniform
from 1 to 0; the model is never evaluated at t = 0 (the last step lands on the one-step
prediction of Eq. 8). Guidance wraps ``model`` (:mod:`.guidance`) and never edits a sampler.
"""

from __future__ import annotations

import math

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



def lambda_grid(sde: VPSDE, steps: int, t_last: float) -> list[float]:
    """Return ``steps`` times from 1 to ``t_last``, uniform in ``lambda = -log sigma_t``, then 0.

    ``steps + 1`` times in all: the grid of :func:`dpm_solver_sample` (log-SNR ``lambda``).
    """
    if isinstance(steps, bool) or int(steps) != steps or int(steps) < 1:
        raise ValueError(f'steps must be an integer >= 1, got {steps!r}')
    if not 0 < t_last < 1:
        raise ValueError(f't_last must be in (0, 1), got {t_last}')
    ends = torch.tensor([1.0, float(t_last)], dtype=torch.float64)
    lam = -torch.log(sde.sigma(ends))
    grid = torch.linspace(float(lam[0]), float(lam[1]), int(steps), dtype=torch.float64)
    times = sde.t_of_sigma(torch.exp(-grid)) if steps > 1 else ends[:1]
    return [1.0] + times[1:].tolist() + [0.0]


#: Last time the DPM-Solver evaluates the model at, before its final one-step prediction.
DPM_T_LAST = 0.005


@torch.no_grad()
def dpm_solver_sample(model: Denoiser, sde: VPSDE, x_1: torch.Tensor, cond: Cond,
                      steps: int, t_last: float = DPM_T_LAST) -> torch.Tensor:
    """DPM-Solver++(2M) on the probability-flow ODE of Eq. 7 (Lu et al. 2022): ``steps`` calls.

    The ODE in data prediction ``D = x-hat`` (Eq. 8) and log-SNR ``lambda`` is solved by the
    multistep second-order update
    ``x_i = (s_i / s_{i-1}) x_{i-1} - a_i (exp(-h_i) - 1) (D_{i-1} + (D_{i-1} - D_{i-2}) / 2r_i)``
    with ``a = sqrt(alpha_t)``, ``s = sqrt(1 - alpha_t)``, ``h_i = lambda_i - lambda_{i-1}``,
    ``r_i = h_{i-1} / h_i``; first order on the first step. The model is evaluated at
    :func:`lambda_grid`'s times and the last step lands on the one-step prediction at
    ``t_last``, as DDIM's last step does. ``x_1 [B, D]`` -> ``x_0 [B, D]``.
    """
    grid = lambda_grid(sde, steps, t_last)
    x, prev = x_1, None
    for t, t_next in zip(grid[:-1], grid[1:], strict=True):
        tt = torch.full((len(x),), float(t), dtype=x.dtype)
        d = predict_x0(sde, x, tt, model(x, tt, cond))
        if t_next <= 0:
            return d
        a, a_next = sde.alpha(torch.tensor([t, t_next], dtype=torch.float64)).tolist()
        lam, lam_next = 0.5 * math.log(a / (1 - a)), 0.5 * math.log(a_next / (1 - a_next))
        h = lam_next - lam
        if prev is not None:
            r = prev[1] / h
            d_use = d + (d - prev[0]) / (2 * r)
        else:
            d_use = d
        x = (math.sqrt((1 - a_next) / (1 - a)) * x
             - math.sqrt(a_next) * math.expm1(-h) * d_use)
        prev = (d, h)
    return x


#: The samplers by name, and each one's default number of model evaluations. DPM-Solver++(2M)
#: at 12 evaluations lies 2x closer to the ODE's solution than DDIM at 32 (``BENCHMARKS.md``).
SAMPLERS = {'ddim': ddim_sample, 'dpm2m': dpm_solver_sample}
DEFAULT_STEPS = {'ddim': 32, 'dpm2m': 12}


def get_sampler(name: str):
    """Return the sampler called ``name`` (ValueError naming the known ones)."""
    if name not in SAMPLERS:
        raise ValueError(f'unknown sampler {name!r}; known: {", ".join(SAMPLERS)}')
    return SAMPLERS[name]
