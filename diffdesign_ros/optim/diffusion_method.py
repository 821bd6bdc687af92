"""The diffusion methods behind the ask/tell contract: ``diffusion`` and ``diffusion_ps``.

``diffusion`` samples batches from the prior with classifier-free guidance (Eq. 10) through
the DDIM sampler (Eq. 7); each batch is one ask, its energies one tell (the method learns
nothing from them, like random search from a learned proposal). ``diffusion_ps`` runs particle
sampling of the base distribution (Algorithm 1, :mod:`diffdesign_ros.diffusion.particles`):
each round's N particles are decoded, evaluated, added to the archive, and the next round's
base points are drawn from the archive by ``softmax(-E / tau)`` and perturbed by ``sigma``.

Both take optional energy guidance (Eq. 9, ``guidance`` = one of the four variants): the
sampler is then integrated one step per ask. Each step asks for the energies and gradients of
the one-step predictions x-hat (Eq. 8), clipped to the bounds, and the tell applies the guided
step; the batch's final designs are a last ask without gradients. Every one of these
evaluations is a budgeted, recorded simulator call: a guided batch of N designs over S steps
costs N (S + 1) calls. Gradients come in design units and are taken to the prior's units by
the chain rule (:meth:`~diffdesign_ros.diffusion.normalize.DesignScaler.grad_to_unit`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from diffdesign_ros.diffusion.guidance import GUIDANCE_VARIANTS, classifier_free, energy_guided
from diffdesign_ros.diffusion.particles import Archive, ps_resample
from diffdesign_ros.diffusion.prior import Prior, load_prior_for
from diffdesign_ros.diffusion.sampling import ddim_step, get_sampler, time_grid
from diffdesign_ros.diffusion.sde import predict_x0
from diffdesign_ros.physics.tasks import Task


@dataclass(frozen=True)
class DiffusionOptions:
    """Sampling from the prior.

    Attributes:
        weights: prior file ('' = the shipped prior of the task).
        cfg_scale: classifier-free guidance scale lambda of Eq. 10 (0 = the conditional model).
        percentile: cost percentile to condition on, in [0, 1] (0 = the best designs).
        steps: model evaluations of the sampler from t = 1 to 0.
        sampler: ``'ddim'`` (Eq. 7's Euler step; energy guidance steps it) or ``'dpm2m'``
            (DPM-Solver++(2M), unguided sampling only).
        batch: designs sampled per iteration.
        guidance: energy guidance, ``'none'`` or one of linear, linear-unit, cvx, linear-norm.
        guidance_scale: lambda of Eq. 9 (cvx: the weight of the gradient, in [0, 1]).
        tau: temperature of ``pi ~ exp(-E / tau)`` (Eq. 9's tau^-1).

    """

    weights: str = ''
    cfg_scale: float = 2.0
    percentile: float = 0.0
    steps: int = 32
    sampler: str = 'ddim'
    batch: int = 16
    guidance: str = 'none'
    guidance_scale: float = 0.1
    tau: float = 1.0

    def validate(self) -> None:
        """Raise ValueError for settings the method cannot run with."""
        if not self.cfg_scale >= 0:
            raise ValueError(f'cfg_scale must be >= 0, got {self.cfg_scale}')
        if not 0 <= self.percentile <= 1:
            raise ValueError(f'percentile must be in [0, 1], got {self.percentile}')
        if not 1 <= self.steps <= 1000:
            raise ValueError(f'steps must be in [1, 1000], got {self.steps}')
        if not 1 <= self.batch <= 4096:
            raise ValueError(f'batch must be in [1, 4096], got {self.batch}')
        get_sampler(self.sampler)
        if self.sampler != 'ddim' and self.guidance != 'none':
            raise ValueError(f'energy guidance steps the ddim sampler; sampler '
                             f'{self.sampler!r} samples unguided only')
        if self.guidance not in ('none', *GUIDANCE_VARIANTS):
            raise ValueError(f'guidance must be none or one of {", ".join(GUIDANCE_VARIANTS)}, '
                             f'got {self.guidance!r}')
        if not self.guidance_scale >= 0 or (self.guidance == 'cvx' and self.guidance_scale > 1):
            raise ValueError('guidance_scale must be >= 0 (cvx: in [0, 1])')
        if not self.tau > 0:
            raise ValueError(f'tau must be > 0, got {self.tau}')


@dataclass(frozen=True)
class DiffusionPSOptions(DiffusionOptions):
    """Particle sampling of the base distribution (Algorithm 1) on top of the sampler.

    Attributes:
        particles: N, particles per round (each round is one batch; ``batch`` is unused).
        rounds: K, rounds to run (0 = until the budget is spent).
        sigma: standard deviation of the perturbation of resampled base points.
        tau: temperature of the importance weights ``exp(-E / tau)``.

    """

    particles: int = 16
    rounds: int = 0
    sigma: float = 0.3
    tau: float = 0.02

    def validate(self) -> None:
        """Raise ValueError for settings the method cannot run with."""
        super().validate()
        if not 1 <= self.particles <= 4096:
            raise ValueError(f'particles must be in [1, 4096], got {self.particles}')
        if self.rounds < 0:
            raise ValueError(f'rounds must be >= 0, got {self.rounds}')
        if not self.sigma >= 0:
            raise ValueError(f'sigma must be >= 0, got {self.sigma}')


@dataclass
class DiffusionState:
    """State of a diffusion run.

    Attributes:
        task: the task.
        options: the settings.
        prior: the prior (checked against the task).
        rng: generator of base points and resampling.
        x1: base points of the batch in flight ``[N, D]`` (prior units), or None.
        x: its current ``x_t`` during guided integration ``[N, D]``, or None.
        step: guided integration step of the batch in flight.
        x_hat: the one-step predictions last asked for ``[N, D]`` (guided only).
        pending: what the last ask asked for: ``'guide'`` (x-hat, with gradients) or
            ``'final'`` (the batch's designs).
        archive: Algorithm 1's archives (``diffusion_ps``).
        rounds: completed rounds (batches).
        ps: whether this is ``diffusion_ps``.

    """

    task: Task
    options: DiffusionOptions
    prior: Prior
    rng: np.random.Generator = field(repr=False)
    x1: np.ndarray | None = None
    x: torch.Tensor | None = None
    step: int = 0
    x_hat: torch.Tensor | None = None
    pending: str = 'final'
    archive: Archive | None = None
    rounds: int = 0
    ps: bool = False

    @property
    def guided(self) -> bool:
        """Whether energy guidance is on."""
        return self.options.guidance != 'none'

    @property
    def batch_size(self) -> int:
        """Designs per batch: ``particles`` for PS, ``batch`` otherwise."""
        return self.options.particles if self.ps else self.options.batch


def _init(task: Task, options: DiffusionOptions, seed: int, ps: bool) -> DiffusionState:
    options.validate()
    prior = load_prior_for(options.weights, task)
    prior.cond(task, options.percentile, 1)  # the task, its goal and the percentile fit
    return DiffusionState(task, options, prior, np.random.default_rng(seed), ps=ps,
                          archive=Archive.empty(task.design_dim) if ps else None)


def diffusion_init(task: Task, options: DiffusionOptions, seed: int) -> DiffusionState:
    """Load and check the prior (PriorError: missing, wrong task or size, goal out of range).

    The conditioning percentile is checked too: PriorError above the prior's training data.
    """
    return _init(task, options, seed, ps=False)


def diffusion_ps_init(task: Task, options: DiffusionPSOptions, seed: int) -> DiffusionState:
    """As :func:`diffusion_init`, with an empty archive."""
    return _init(task, options, seed, ps=True)


def _model(state: DiffusionState):
    return classifier_free(state.prior.model, state.options.cfg_scale)


def _cond(state: DiffusionState, n: int):
    return state.prior.cond(state.task, state.options.percentile, n)


def diffusion_ask(state: DiffusionState, n: int) -> np.ndarray:
    """Propose at most ``n`` designs: a decoded batch, or (guided) a step's x-hat.

    An empty array means the method is done (``diffusion_ps`` after ``rounds`` rounds).
    """
    o, sde = state.options, state.prior.sde
    if state.x1 is None:  # a new batch
        if state.ps and o.rounds and state.rounds >= o.rounds:
            return np.zeros((0, state.task.design_dim))
        if state.ps and len(state.archive.energies):
            state.x1 = ps_resample(state.archive.base, state.archive.energies, o.particles,
                                   o.tau, o.sigma, state.rng)
        else:
            state.x1 = state.rng.standard_normal((state.batch_size, state.task.design_dim))
        state.x, state.step = torch.as_tensor(state.x1, dtype=torch.float32), 0
    cond = _cond(state, len(state.x1))
    if state.guided and state.step < o.steps:
        t = torch.full((len(state.x),), float(time_grid(o.steps)[state.step]))
        with torch.no_grad():
            state.x_hat = predict_x0(sde, state.x, t, _model(state)(state.x, t, cond))
        state.pending = 'guide'
        u = state.x_hat.double().numpy()
    else:
        if not state.guided:
            state.x = get_sampler(o.sampler)(_model(state), sde, state.x, cond, o.steps)
        state.pending = 'final'
        u = state.x.double().numpy()
    return state.prior.scaler.from_unit(u)[:n]


def diffusion_wants_gradient(state: DiffusionState) -> bool:
    """Whether the last ask needs gradients (a guided step's x-hat)."""
    return state.pending == 'guide'


def diffusion_tell(state: DiffusionState, designs: np.ndarray, energies: np.ndarray,
                   grads: np.ndarray | None = None) -> DiffusionState:
    """Apply a guided step, or close the batch (PS: archive it, next round's base points)."""
    o = state.options
    if state.pending == 'guide':
        if grads is None:
            raise ValueError('energy guidance needs gradients (a backend with energy_and_grad)')
        g = np.zeros((len(state.x), state.task.design_dim))
        g[:len(grads)] = state.prior.scaler.grad_to_unit(grads)
        g = torch.as_tensor(g, dtype=state.x.dtype)
        x_hat = state.x_hat

        def grad_at(at: torch.Tensor) -> torch.Tensor:
            if not torch.allclose(at, x_hat, atol=1e-5):
                raise RuntimeError('guided step evaluated away from the asked x-hat')
            return g

        model = energy_guided(_model(state), state.prior.sde, grad_at, o.guidance,
                              o.guidance_scale, o.tau)
        grid = time_grid(o.steps).tolist()
        with torch.no_grad():
            state.x = ddim_step(model, state.prior.sde, state.x, grid[state.step],
                                grid[state.step + 1], _cond(state, len(state.x)))
        state.step += 1
        return state
    if state.ps:
        k = len(energies)
        state.archive = state.archive.add(state.x1[:k], np.asarray(designs)[:k], energies)
    state.x1, state.x, state.x_hat, state.step = None, None, None, 0
    state.rounds += 1
    return state


def gradient_needed(options: DiffusionOptions) -> bool:
    """Whether a run with ``options`` asks for gradients (energy guidance on)."""
    return options.guidance != 'none'
