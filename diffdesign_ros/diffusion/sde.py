"""The variance-preserving SDE of the paper (Eq. 3) and its closed-form marginals.

The paper writes ``dx = -beta_t x dt + sqrt(2 beta_t) dw`` on ``t in [0, 1]``: Song et al.'s
VP-SDE with their ``beta(t)`` equal to ``2 beta_t``. With Song's linear schedule
``beta(t) = beta_min + (beta_max - beta_min) t`` the marginal of Eq. 4 is

``p(x_t | x_0) = N(sqrt(alpha_t) x_0, (1 - alpha_t) I)``,
``alpha_t = exp(-int_0^t beta(s) ds) = exp(-beta_min t - (beta_max - beta_min) t^2 / 2)``.

(The tex prints the covariance as ``sqrt(1 - alpha_t) I``; it is ``(1 - alpha_t) I``.) With the
default 0.1 -> 20, ``alpha_1 = 4.5e-5``, so the sampler may start from ``N(0, I)``; a schedule
that leaves ``alpha_1`` large is refused. Everything here is a pure function of torch tensors.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: Sampling starts at N(0, I); a schedule whose alpha_1 exceeds this makes that start wrong.
MAX_ALPHA_1 = 1e-3


@dataclass(frozen=True)
class VPSDE:
    """Linear-schedule VP-SDE (Song et al. 2021, Eq. 3 of the paper with ``beta = beta(t)/2``).

    Attributes:
        beta_min: Song's ``beta(0)``.
        beta_max: Song's ``beta(1)``.
        t_min: smallest time used in training and sampling (the score is singular at 0).

    """

    beta_min: float = 0.1
    beta_max: float = 20.0
    t_min: float = 1e-3

    def validate(self) -> None:
        """Raise ValueError for a schedule under which sampling from N(0, I) is wrong."""
        if not 0 <= self.beta_min <= self.beta_max:
            raise ValueError(f'need 0 <= beta_min <= beta_max, got {self.beta_min}, '
                             f'{self.beta_max}')
        if not 0 < self.t_min < 0.1:
            raise ValueError(f't_min must be in (0, 0.1), got {self.t_min}')
        a1 = self.alpha(torch.tensor(1.0, dtype=torch.float64)).item()
        if a1 > MAX_ALPHA_1:
            raise ValueError(f'alpha_1 = {a1:.3g} > {MAX_ALPHA_1}: p_1 is not N(0, I), so '
                             'sampling from N(0, I) would be wrong; raise beta_max')

    def integral(self, t: torch.Tensor) -> torch.Tensor:
        """``int_0^t beta(s) ds`` (Song's beta), same shape as ``t``."""
        return self.beta_min * t + 0.5 * (self.beta_max - self.beta_min) * t * t

    def alpha(self, t: torch.Tensor) -> torch.Tensor:
        """``alpha_t``: the marginal mean is ``sqrt(alpha_t) x_0``, variance ``1 - alpha_t``."""
        return torch.exp(-self.integral(t))

    def marginal(self, x0: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``[B, D]`` and standard deviation ``[B, 1]`` of ``p(x_t | x_0)`` (Eq. 4)."""
        a = self.alpha(t).reshape(-1, 1)
        return a.sqrt() * x0, (1 - a).sqrt()

    def noise(self, x0: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Noise: ``x_t = sqrt(alpha_t) x_0 + sqrt(1 - alpha_t) eps``, ``[B, D]``, ``t [B]``."""
        mean, std = self.marginal(x0, t)
        return mean + std * eps

    def drift_diffusion(self, x: torch.Tensor, t: torch.Tensor):
        """Forward SDE: drift ``-beta_t x`` ``[B, D]`` and diffusion ``sqrt(2 beta_t)`` ``[B, 1]``.

        ``beta_t`` is the paper's, half of Song's ``beta(t)``.
        """
        beta = 0.5 * (self.beta_min + (self.beta_max - self.beta_min) * t).reshape(-1, 1)
        return -beta * x, torch.sqrt(2 * beta)

    def sigma(self, t: torch.Tensor) -> torch.Tensor:
        """``sigma_t = sqrt(1 - alpha_t) / sqrt(alpha_t)``, the noise level of Eq. 7."""
        a = self.alpha(t)
        return torch.sqrt((1 - a) / a)

    def t_of_sigma(self, sigma: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`sigma`: the time whose noise level is ``sigma`` (``sigma > 0``)."""
        # alpha = 1 / (1 + sigma^2), so int beta = log(1 + sigma^2): solve the quadratic in t.
        target = torch.log1p(sigma * sigma)
        a = 0.5 * (self.beta_max - self.beta_min)
        b = self.beta_min
        if a == 0:
            return target / b
        return (-b + torch.sqrt(b * b + 4 * a * target)) / (2 * a)


def predict_x0(sde: VPSDE, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """One-step prediction ``x-hat = (x_t - sqrt(1 - alpha_t) eps) / sqrt(alpha_t)`` (Eq. 8)."""
    a = sde.alpha(t).reshape(-1, 1)
    return (x_t - (1 - a).sqrt() * eps) / a.sqrt()


def score_from_eps(sde: VPSDE, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``grad log p_t(x) = -eps / sqrt(1 - alpha_t)`` (Eq. 6)."""
    return -eps / (1 - sde.alpha(t).reshape(-1, 1)).sqrt()


def eps_from_score(sde: VPSDE, score: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`score_from_eps`: the noise prediction of an exact score."""
    return -score * (1 - sde.alpha(t).reshape(-1, 1)).sqrt()


def dsm_loss(eps_pred: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """Denoising score matching with the eps parameterisation (Eq. 5): mean ``|eps_pred - eps|^2``.

    Summed over the design's D parameters, averaged over the batch.
    """
    return ((eps_pred - eps) ** 2).sum(-1).mean()

