"""The denoiser contract ``eps(x_t, t, cond) -> eps`` and the paper's "simple MLP" denoiser.

Designs enter the denoiser normalised to ``[-1, 1]`` per parameter (:mod:`.normalize`). The
condition (:class:`Cond`) holds what classifier-free guidance conditions on (Eq. 10): the task
(an index into the prior's task list), its goal c (normalised, with a flag for tasks that have
none) and the design's cost percentile within its (task, c), 0 = best. A row whose ``null``
flag is set is unconditional: its condition embedding is replaced by a learned null vector,
which training sets at random (condition dropout) so that one network gives both ``eps(x, c, t)``
and ``eps(x, t)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import nn


@dataclass(frozen=True)
class Cond:
    """Conditioning of a batch of B designs.

    Attributes:
        task: int64 ``[B]``, index into the prior's task names.
        goal: float ``[B, G]``, goal c normalised to the task's in-distribution range
            (``[-1, 1]`` inside it; 0 for tasks without a goal; G = 2), or a scene prior's
            scene features (G = 13, :mod:`diffdesign_ros.physics.scenes`).
        has_goal: float ``[B]``, 1 where the task has a goal c.
        percentile: float ``[B]``, cost percentile in ``[0, 1]``, 0 = best.
        null: bool ``[B]``, rows to treat as unconditional.

    """

    task: torch.Tensor
    goal: torch.Tensor
    has_goal: torch.Tensor
    percentile: torch.Tensor
    null: torch.Tensor

    def __len__(self) -> int:
        """Batch size B."""
        return len(self.task)

    def with_null(self, null: torch.Tensor | bool) -> Cond:
        """Return the same condition with ``null`` replaced (a bool or a ``[B]`` mask)."""
        mask = torch.as_tensor(null, dtype=torch.bool).expand(len(self)).clone()
        return Cond(self.task, self.goal, self.has_goal, self.percentile, mask)

    @staticmethod
    def cat(a: Cond, b: Cond) -> Cond:
        """Concatenate two conditions along the batch."""
        return Cond(*(torch.cat([getattr(a, k), getattr(b, k)]) for k in
                      ('task', 'goal', 'has_goal', 'percentile', 'null')))

    @staticmethod
    def repeat(task: int, goal, has_goal: bool, percentile: float, n: int,
               dtype=torch.float32) -> Cond:
        """One condition repeated ``n`` times (sampling: every design for the same c)."""
        return Cond(task=torch.full((n,), int(task), dtype=torch.int64),
                    goal=torch.as_tensor(goal, dtype=dtype).reshape(1, -1).repeat(n, 1),
                    has_goal=torch.full((n,), float(has_goal), dtype=dtype),
                    percentile=torch.full((n,), float(percentile), dtype=dtype),
                    null=torch.zeros(n, dtype=torch.bool))


class Denoiser(Protocol):
    """``eps(x_t [B, D], t [B], cond) -> eps [B, D]``: the noise prediction of Eq. 5."""

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        """Predict the noise in ``x_t`` at times ``t``."""


def time_features(t: torch.Tensor, n_freq: int) -> torch.Tensor:
    """Sinusoidal features ``[B, 2 n_freq]`` of ``t [B]`` in ``[0, 1]`` (log-spaced)."""
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), n_freq, dtype=t.dtype,
                                     device=t.device))
    arg = t.reshape(-1, 1) * freqs * math.pi
    return torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1)


@dataclass(frozen=True)
class MLPConfig:
    """Size of the MLP denoiser.

    Attributes:
        dim: design parameters D.
        n_tasks: tasks the prior knows (rows of the task embedding).
        hidden: width of the hidden layers.
        layers: hidden layers (residual blocks).
        embed: width of the time and condition embeddings.
        n_freq: sinusoidal frequencies of the time features.
        goal_dim: width G of the goal features (2: a goal c; a scene prior: its scene
            features).

    """

    dim: int
    n_tasks: int = 1
    hidden: int = 256
    layers: int = 4
    embed: int = 64
    n_freq: int = 16
    goal_dim: int = 2

    def validate(self) -> None:
        """Raise ValueError for a configuration that cannot be built."""
        for name in ('dim', 'n_tasks', 'hidden', 'layers', 'embed', 'n_freq', 'goal_dim'):
            if int(getattr(self, name)) < 1:
                raise ValueError(f'{name} must be >= 1, got {getattr(self, name)}')


class _Block(nn.Module):
    """Residual block: ``h + W2 silu(W1 silu(LN(h)) + emb)``."""

    def __init__(self, hidden: int, embed: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.lin1 = nn.Linear(hidden, hidden)
        self.emb = nn.Linear(embed, hidden)
        self.lin2 = nn.Linear(hidden, hidden)

    def forward(self, h: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        z = self.lin1(nn.functional.silu(self.norm(h))) + self.emb(emb)
        return h + self.lin2(nn.functional.silu(z))


class MLPDenoiser(nn.Module):
    """MLP ``eps(x_t, t, cond)`` with a time embedding and a condition embedding.

    The condition embedding is the sum of a task embedding and MLPs of the goal features
    ``(goal, has_goal)`` and of the percentile; ``null`` rows get a learned vector instead.
    The output layer starts at zero, so an untrained model predicts ``eps = 0``.
    """

    def __init__(self, cfg: MLPConfig) -> None:
        """Build the layers of ``cfg`` (output layer at zero)."""
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        e, h = cfg.embed, cfg.hidden
        self.time = nn.Sequential(nn.Linear(2 * cfg.n_freq, e), nn.SiLU(), nn.Linear(e, e))
        self.task = nn.Embedding(cfg.n_tasks, e)
        self.goal = nn.Sequential(nn.Linear(cfg.goal_dim + 1, e), nn.SiLU(), nn.Linear(e, e))
        self.pct = nn.Sequential(nn.Linear(1, e), nn.SiLU(), nn.Linear(e, e))
        self.null = nn.Parameter(torch.zeros(e))
        self.inp = nn.Linear(cfg.dim, h)
        self.blocks = nn.ModuleList(_Block(h, e) for _ in range(cfg.layers))
        self.out_norm = nn.LayerNorm(h)
        self.out = nn.Linear(h, cfg.dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self._cond_cache: tuple = (None, None, None)  # (cond, dtype, embedding), inference only

    def cond_embedding(self, cond: Cond, dtype) -> torch.Tensor:
        """Condition embedding ``[B, embed]`` (the null vector on ``null`` rows).

        Without autograd (sampling) the embedding of the last condition object is reused: a
        sampler passes the same condition at every step.
        """
        if not torch.is_grad_enabled():
            last, last_dtype, emb = self._cond_cache
            if last is cond and last_dtype == dtype:
                return emb
            emb = self._cond_embedding(cond, dtype)
            self._cond_cache = (cond, dtype, emb)
            return emb
        return self._cond_embedding(cond, dtype)

    def _cond_embedding(self, cond: Cond, dtype) -> torch.Tensor:
        goal = torch.cat([cond.goal.to(dtype) * cond.has_goal.to(dtype)[:, None],
                          cond.has_goal.to(dtype)[:, None]], dim=-1)
        c = (self.task(cond.task) + self.goal(goal)
             + self.pct(cond.percentile.to(dtype)[:, None]))
        return torch.where(cond.null[:, None], self.null.to(dtype).expand_as(c), c)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: Cond) -> torch.Tensor:
        """Noise prediction ``[B, D]`` for ``x_t [B, D]``, ``t [B]`` (or a scalar)."""
        dtype = self.inp.weight.dtype
        x = x_t.to(dtype)
        t = torch.as_tensor(t, dtype=dtype).reshape(-1).expand(len(x))
        emb = self.time(time_features(t, self.cfg.n_freq)) + self.cond_embedding(cond, dtype)
        h = self.inp(x)
        for block in self.blocks:
            h = block(h, emb)
        return self.out(nn.functional.silu(self.out_norm(h))).to(x_t.dtype)
