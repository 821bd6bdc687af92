"""Guidance as wrappers: each takes a denoiser and returns a denoiser; samplers never change.

* :func:`classifier_free` - Eq. 10, ``eps~ = (1 + lambda) eps(x, c, t) - lambda eps(x, t)``.
* :func:`energy_guided` - Eq. 9, ``eps~ = eps + lambda tau^-1 sqrt(1 - alpha_t) grad E(x-hat)``
  with the gradient taken at the one-step prediction x-hat (Eq. 8), in one of the appendix's
  four ways of combining it with ``eps`` (:data:`GUIDANCE_VARIANTS`, :func:`combine`).

Gradients are in the denoiser's (normalised) design units: the caller converts ``dE/dx`` with
:meth:`~diffdesign_ros.diffusion.normalize.DesignScaler.grad_to_unit`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from diffdesign_ros.diffusion.denoiser import Cond, Denoiser
from diffdesign_ros.diffusion.sde import VPSDE, predict_x0

#: The appendix's combinations of the energy gradient with the noise prediction.
GUIDANCE_VARIANTS = ('linear', 'linear-unit', 'cvx', 'linear-norm')


def classifier_free(model: Denoiser, scale: float) -> Denoiser:
    """Classifier-free guidance (Eq. 10) of a model trained with condition dropout.

    ``scale = 0`` returns ``model`` itself: the conditional model. Conditional and null rows
    go through the network as one batch of 2B.
    """
    if not scale >= 0:
        raise ValueError(f'cfg_scale must be >= 0, got {scale}')
    if scale == 0:
        return model

    doubled: list = [None, None]  # (cond, its [cond; null] batch): built once per sampling run

    def guided(x_t: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        n = len(x_t)
        t = torch.as_tensor(t, dtype=x_t.dtype).reshape(-1).expand(n)
        if doubled[0] is not cond:
            doubled[:] = [cond, Cond.cat(cond.with_null(False), cond.with_null(True))]
        both = model(torch.cat([x_t, x_t]), torch.cat([t, t]), doubled[1])
        eps_c, eps_u = both[:n], both[n:]
        return (1 + scale) * eps_c - scale * eps_u

    return guided


def _unit(v: torch.Tensor) -> torch.Tensor:
    """Rows of ``v [B, D]`` scaled to norm 1 (zero rows stay zero)."""
    norm = v.norm(dim=-1, keepdim=True)
    return torch.where(norm > 0, v / norm.clamp_min(1e-30), torch.zeros_like(v))


def combine(variant: str, eps: torch.Tensor, grad: torch.Tensor, scale: float,
            weight: torch.Tensor) -> torch.Tensor:
    """Combine ``eps [B, D]`` with ``grad = dE/dx(x-hat) [B, D]`` (appendix "Energy guidance").

    ``weight [B, 1]`` is ``tau^-1 sqrt(1 - alpha_t)`` of Eq. 9; only ``linear`` uses it, the
    other variants fix the added vector's norm instead:

    * ``linear``: ``eps + scale * weight * grad`` (Eq. 9 as printed);
    * ``linear-unit``: ``eps + scale * grad / |grad|`` (adds a vector of norm ``scale``);
    * ``linear-norm``: ``eps + scale * |eps| grad / |grad|`` (norm ``scale * |eps|``);
    * ``cvx``: ``(1 - scale) eps + scale |eps| grad / |grad|``, ``scale in [0, 1]``: a convex
      combination of ``eps`` and the gradient direction at ``eps``'s norm (the paper leaves the
      weights open; matching the norms keeps both ends on one scale), so its norm is at most
      ``|eps|``.
    """
    if variant == 'linear':
        return eps + scale * weight * grad
    if variant == 'linear-unit':
        return eps + scale * _unit(grad)
    eps_norm = eps.norm(dim=-1, keepdim=True)
    if variant == 'linear-norm':
        return eps + scale * eps_norm * _unit(grad)
    if variant == 'cvx':
        if not 0 <= scale <= 1:
            raise ValueError(f'cvx guidance needs a scale in [0, 1], got {scale}')
        return (1 - scale) * eps + scale * eps_norm * _unit(grad)
    raise ValueError(f'unknown guidance {variant!r}; known: {", ".join(GUIDANCE_VARIANTS)}')


def energy_guided(model: Denoiser, sde: VPSDE, grad_fn: Callable[[torch.Tensor], torch.Tensor],
                  variant: str, scale: float, tau: float = 1.0) -> Denoiser:
    """Energy guidance (Eq. 9): ``grad_fn(x-hat [B, D]) -> dE/dx [B, D]`` at the prediction.

    ``grad_fn`` gets the one-step prediction x-hat (Eq. 8) of ``model``'s own noise estimate
    and returns the energy gradient there, in normalised design units.
    """
    if variant not in GUIDANCE_VARIANTS:
        raise ValueError(f'unknown guidance {variant!r}; known: {", ".join(GUIDANCE_VARIANTS)}')
    if not scale >= 0 or not tau > 0:
        raise ValueError(f'need guidance_scale >= 0 and tau > 0, got {scale}, {tau}')

    def guided(x_t: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        t = torch.as_tensor(t, dtype=x_t.dtype).reshape(-1).expand(len(x_t))
        eps = model(x_t, t, cond)
        x_hat = predict_x0(sde, x_t, t, eps)
        grad = torch.as_tensor(grad_fn(x_hat.detach()), dtype=eps.dtype)
        weight = (1 - sde.alpha(t)).sqrt().reshape(-1, 1) / tau
        return combine(variant, eps, grad, scale, weight)

    return guided
