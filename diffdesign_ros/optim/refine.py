"""``diffusion_refine``: the prior's samples handed to a local search, under one budget.

Two phases over one explicit state, each batch a budgeted, published and recorded call like
any other method's:

1. **Prior.** ``samples`` calls of particle sampling (Algorithm 1, exactly ``diffusion_ps``
   with the same options and seed: its first batch is the prior's first batch).
2. **Local search** from the best designs found so far, for the rest of the budget:

   * ``refiner='cmaes'``: pycma's CMA-ES in unit coordinates, started at the best design with
     a step size and per-coordinate scales from the spread of the ``elite`` best designs
     (``sigma0 = sigma_scale x`` their RMS standard deviation, at least ``min_sigma``; pycma's
     ``CMA_stds`` the per-coordinate ratios), population ``population``;
   * ``refiner='adam'``: Adam on the simulator's exact design gradients (each gradient one
     call) from the ``batch`` best designs, learning rate ``lr``.

The prior phase does not depend on the budget, so a run's first ``samples`` calls are the same
under any budget, and the best after N calls of a longer run is that of a run of N calls.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from diffdesign_ros.optim import diffusion_method as dm
from diffdesign_ros.optim import methods, peers
from diffdesign_ros.physics.tasks import Task

REFINERS = ('cmaes', 'adam')
#: Step of a CMA-ES restart (from a uniform point, far from the prior's designs): the peer's.
RESTART_SIGMA = peers.CMAESOptions.sigma0


@dataclass(frozen=True)
class RefineOptions(dm.DiffusionPSOptions):
    """The prior's particle sampling, then a local search.

    Attributes:
        samples: calls spent on the prior (rounds of ``particles`` designs; >= 1).
        refiner: ``'cmaes'`` or ``'adam'`` (gradients from the run's backend).
        elite: best designs whose spread sets CMA-ES's initial step and scales.
        population: CMA-ES population.
        sigma_scale: CMA-ES's initial step as a multiple of the elites' RMS spread.
        min_sigma: smallest initial step of CMA-ES, in unit coordinates.
        restarts: CMA-ES restarts after its termination criteria (from uniform points, step
            0.3, IPOP); a strategy that stops with none left ends the run.
        lr: Adam's learning rate [design units].
        batch: designs Adam refines side by side (the best ones of the prior phase).

    """

    samples: int = 32
    refiner: str = 'cmaes'
    elite: int = 8
    population: int = 16
    sigma_scale: float = 1.0
    min_sigma: float = 0.02
    restarts: int = 0
    lr: float = 0.01
    batch: int = 8

    def validate(self) -> None:
        """Raise ValueError for settings the method cannot run with."""
        super().validate()
        if self.guidance != 'none':
            raise ValueError('diffusion_refine samples the prior unguided (guidance none); its '
                             'local search follows the simulator instead')
        if self.rounds:
            raise ValueError('diffusion_refine spends `samples` calls on the prior; rounds must '
                             'be 0')
        if self.samples < 1:
            raise ValueError(f'samples must be >= 1, got {self.samples}')
        if self.refiner not in REFINERS:
            raise ValueError(f'refiner must be one of {", ".join(REFINERS)}, '
                             f'got {self.refiner!r}')
        if self.refiner == 'cmaes':
            if not 2 <= self.elite <= self.samples:
                raise ValueError(f'elite must be in [2, samples = {self.samples}] (the best of '
                                 f'the prior\'s designs), got {self.elite}')
            if not self.sigma_scale > 0 or not 0 < self.min_sigma <= 1:
                raise ValueError('sigma_scale must be > 0 and min_sigma in (0, 1]')
            self.cma_options(RESTART_SIGMA).validate()
        else:
            methods.AdamOptions(batch=self.batch, lr=self.lr).validate()
            if self.batch > self.samples:
                raise ValueError(f'batch must be <= samples = {self.samples} (Adam refines the '
                                 f'best of the prior\'s designs), got {self.batch}')

    def cma_options(self, sigma0: float) -> peers.CMAESOptions:
        """Return the CMA-ES settings of the local search (``sigma0``: its restarts' step)."""
        return peers.CMAESOptions(population=self.population, sigma0=sigma0, init='flat',
                                  restarts=self.restarts,
                                  max_population=max(256, self.population))

    @property
    def largest_batch(self) -> int:
        """Largest batch a run asks for (either phase, CMA-ES's restarts included)."""
        local = self.cma_options(RESTART_SIGMA).largest_batch if self.refiner == 'cmaes' \
            else self.batch
        return max(self.particles, local)


@dataclass
class RefineState:
    """State of ``diffusion_refine``.

    Attributes:
        task: the task.
        options: the settings.
        prior: the particle-sampling state of the prior phase (its archive holds every
            design the phase evaluated, with its energy: where the local search starts).
        used: calls spent in the prior phase.
        local: the local search's state (``CMAESState`` or ``AdamState``), None before.
        seed: the run's seed (the local search's generator is derived from it).

    """

    task: Task
    options: RefineOptions
    prior: dm.DiffusionState
    used: int = 0
    local: Any = None
    seed: int = 0


def refine_init(task: Task, options: RefineOptions, seed: int) -> RefineState:
    """Load and check the prior as ``diffusion_ps`` does (PriorError if it does not fit)."""
    prior = dm.diffusion_ps_init(task, options, seed)
    return RefineState(task, options, prior, seed=int(seed))


def cma_start(task: Task, designs: np.ndarray, energies: np.ndarray,
              options: RefineOptions) -> tuple[np.ndarray, float, np.ndarray]:
    """CMA-ES's start from evaluated designs ``[n, D]``: ``(x0 [D], sigma0, stds [D])``.

    ``x0`` is the best design in unit coordinates; the ``elite`` best give the spread: ``sigma0
    = max(min_sigma, sigma_scale x RMS(std))`` and ``stds = std / RMS(std)`` (floored so that no
    coordinate starts frozen).
    """
    order = np.argsort(energies, kind='stable')
    u = peers.to_unit(task, designs[order[:options.elite]])
    std = u.std(0)
    rms = float(np.sqrt(np.mean(std ** 2)))
    sigma0 = max(options.min_sigma, options.sigma_scale * rms)
    stds = np.maximum(std / rms, 0.1) if rms > 0 else np.ones(task.design_dim)
    return u[0], sigma0, stds


def _start_local(state: RefineState) -> Any:
    o, t, archive = state.options, state.task, state.prior.archive
    rng = np.random.default_rng([state.seed, 1])
    if o.refiner == 'cmaes':
        x0, sigma0, stds = cma_start(t, archive.designs, archive.energies, o)
        es = peers.new_strategy(x0, sigma0, o.population, rng, stds)
        return peers.CMAESState(t, o.cma_options(RESTART_SIGMA), es, rng,
                                population=o.population)
    best = archive.designs[np.argsort(archive.energies, kind='stable')[:o.batch]]
    return methods.adam_from(t, methods.AdamOptions(batch=len(best), lr=o.lr), best)


def _local_method(state: RefineState) -> methods.Method:
    return methods.get_method(state.options.refiner)


def refine_ask(state: RefineState, n: int) -> np.ndarray:
    """Propose at most ``n`` designs: a prior round while ``samples`` lasts, then the search's."""
    o = state.options
    if state.used < o.samples:
        return dm.diffusion_ask(state.prior, min(n, o.samples - state.used))
    if state.local is None:
        state.local = _start_local(state)
    return _local_method(state).ask(state.local, n)


def refine_wants_gradient(state: RefineState) -> bool:
    """Whether the last ask needs gradients (Adam's steps)."""
    return state.local is not None and state.options.refiner == 'adam'


def refine_tell(state: RefineState, designs: np.ndarray, energies: np.ndarray,
                grads: np.ndarray | None = None) -> RefineState:
    """Tell the phase that asked for the batch (the prior's archives it)."""
    if state.local is None:
        state.prior = dm.diffusion_tell(state.prior, designs, energies, grads)
        state.used += len(energies)
    else:
        state.local = _local_method(state).tell(state.local, designs, energies, grads)
    return state


def gradient_needed(options: RefineOptions) -> bool:
    """Whether a run with ``options`` asks for gradients (the Adam refiner)."""
    return options.refiner == 'adam'
