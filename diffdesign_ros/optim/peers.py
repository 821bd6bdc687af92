"""The peers a practitioner would pick, behind the ask/tell contract: CMA-ES and BO.

Each is a thin adapter over its library, called as that library's users call it:

* ``cmaes``: ``cma.CMAEvolutionStrategy`` (pycma) in unit coordinates ``u = (x - lower) /
  (upper - lower)`` with pycma's own box handling (``bounds = [0, 1]``), its random numbers
  drawn from the run's generator (``randn`` option) so that a seed repeats a run exactly and
  two runs in one process do not share numpy's global state. A stopped strategy (pycma's
  termination criteria) restarts with a doubled population (IPOP, as ``cma.fmin`` does).
* ``bo``: Bayesian optimisation with BoTorch: a GP (``SingleTaskGP``, ARD on the unit cube,
  standardised outcomes) refit to every design so far, and a batch of ``batch`` designs that
  maximise q-LogNEI (``qLogNoisyExpectedImprovement``) by ``optimize_acqf``. With
  ``trust_region`` the acquisition is optimised inside a box around the best design whose
  side grows after successes and shrinks after failures, and a collapsed box restarts from
  fresh Sobol points with a GP of the designs told since (TuRBO-1, Eriksson et al. 2019).
  A GP fit or acquisition that fails numerically gives a uniform batch in the box instead.

Both spend the budget exactly: the run loop asks for at most the calls left, and a last
population cut short is not told to the strategy (no iteration follows it).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from diffdesign_ros.physics.tasks import Task

INITS = ('flat', 'random')
#: Held while a BO ask seeds and uses torch's global generator (see :func:`bo_ask`).
_TORCH_RNG = threading.Lock()


def to_unit(task: Task, x: np.ndarray) -> np.ndarray:
    """Map designs ``[..., D]`` to unit coordinates over the task's bounds."""
    return (np.asarray(x, np.float64) - task.lower) / (task.upper - task.lower)


def from_unit(task: Task, u: np.ndarray) -> np.ndarray:
    """Map unit coordinates ``[..., D]`` to designs, clipped to the bounds (rounding only)."""
    x = task.lower + np.asarray(u, np.float64) * (task.upper - task.lower)
    return np.clip(x, task.lower, task.upper)


def _start(task: Task, init: str, rng: np.random.Generator) -> np.ndarray:
    """Start point in unit coordinates ``[D]``: the flat tool or a uniform draw."""
    if init == 'flat':
        return to_unit(task, task.flat_design(1)[0])
    return rng.uniform(0.0, 1.0, task.design_dim)


# ------------------------------------------------------------------------------------ CMA-ES
@dataclass(frozen=True)
class CMAESOptions:
    """CMA-ES (pycma) settings, in unit coordinates over the task's bounds.

    Attributes:
        population: candidates per iteration (pycma's ``popsize``; the last may be fewer).
        sigma0: initial step size, in unit coordinates.
        init: initial mean, ``'flat'`` (the flat tool) or ``'random'`` (uniform draw).
        restarts: restarts allowed after pycma's termination criteria (IPOP: population x2,
            at most ``max_population``); a strategy that stops with none left ends the run.
        max_population: the largest population a restart may double to.

    """

    population: int = 16
    sigma0: float = 0.3
    init: str = 'flat'
    restarts: int = 9
    max_population: int = 256

    def validate(self) -> None:
        """Raise ValueError for settings the method cannot run with."""
        if not 4 <= self.population <= 4096:
            raise ValueError(f'population must be in [4, 4096], got {self.population}')
        if not 0 < self.sigma0 <= 1:
            raise ValueError(f'sigma0 must be in (0, 1] (unit coordinates), got {self.sigma0}')
        if self.init not in INITS:
            raise ValueError(f"init must be 'flat' or 'random', got {self.init!r}")
        if self.restarts < 0:
            raise ValueError(f'restarts must be >= 0, got {self.restarts}')
        if not self.population <= self.max_population <= 4096:
            raise ValueError(f'max_population must be in [population, 4096], got '
                             f'{self.max_population}')

    @property
    def largest_batch(self) -> int:
        """Largest batch a run asks for (its restarts' populations included)."""
        if not self.restarts:
            return self.population
        return min(self.max_population, self.population * 2 ** min(self.restarts, 12))


@dataclass
class CMAESState:
    """State of CMA-ES.

    Attributes:
        task: the task.
        options: the settings.
        es: pycma's ``CMAEvolutionStrategy`` (its mean, covariance and step size).
        rng: the run's generator (pycma's ``randn`` and restart points).
        asked: unit coordinates of the population in flight ``[P, D]``, or None.
        restarts: restarts done.
        population: population of the current strategy (doubles at each restart).

    """

    task: Task
    options: CMAESOptions
    es: Any
    rng: np.random.Generator = field(repr=False)
    asked: np.ndarray | None = None
    restarts: int = 0
    population: int = 16


def new_strategy(x0: np.ndarray, sigma0: float, population: int,
                 rng: np.random.Generator, stds: np.ndarray | None = None):
    """Return a pycma strategy on ``[0, 1]^D`` from ``x0 [D]`` whose noise is ``rng``'s.

    ``stds [D]`` (optional) scales the initial step size per coordinate (pycma's
    ``CMA_stds``).
    """
    import cma  # noqa: PLC0415

    opts = {'popsize': int(population), 'bounds': [0.0, 1.0], 'verbose': -9,
            'randn': lambda *shape: rng.standard_normal(shape), 'seed': np.nan,
            'verb_log': 0, 'verb_disp': 0, 'tolflatfitness': 10, 'maxiter': np.inf}
    if stds is not None:
        opts['CMA_stds'] = [float(s) for s in stds]
    return cma.CMAEvolutionStrategy(np.clip(x0, 0.0, 1.0).tolist(), float(sigma0), opts)


def cmaes_init(task: Task, options: CMAESOptions, seed: int) -> CMAESState:
    """Start pycma at the flat tool or a uniform random design, step size ``sigma0``."""
    options.validate()
    rng = np.random.default_rng(seed)
    es = new_strategy(_start(task, options.init, rng), options.sigma0, options.population, rng)
    return CMAESState(task, options, es, rng, population=options.population)


def cmaes_ask(state: CMAESState, n: int) -> np.ndarray:
    """Ask pycma for a population; return its first ``n`` as designs ``[min(P, n), D]``.

    A strategy that met pycma's termination criteria restarts from a uniform point with a
    doubled population (IPOP); with no restart left the ask is empty, which ends the run (a
    stopped strategy asked again diverges).
    """
    if state.es.stop():
        if state.restarts >= state.options.restarts:
            return np.zeros((0, state.task.design_dim))
        state.restarts += 1
        state.population = min(2 * state.population, state.options.max_population)
        state.es = new_strategy(state.rng.uniform(0.0, 1.0, state.task.design_dim),
                                state.options.sigma0, state.population, state.rng)
    state.asked = np.asarray(state.es.ask(), np.float64)
    return from_unit(state.task, state.asked[:n])


def cmaes_tell(state: CMAESState, designs: np.ndarray, energies: np.ndarray,
               grads: np.ndarray | None = None) -> CMAESState:
    """Tell pycma the energies of a whole population (a cut last one ends the run)."""
    if state.asked is not None and len(energies) == len(state.asked):
        state.es.tell(list(state.asked), [float(e) for e in energies])
    state.asked = None
    return state


# ---------------------------------------------------------------------------------------- BO
@dataclass(frozen=True)
class BOOptions:
    """Bayesian optimisation (BoTorch) settings, in unit coordinates over the task's bounds.

    Attributes:
        batch: designs per iteration (q of q-LogNEI).
        init_points: Sobol points evaluated before the first GP (at least 2).
        init: ``'flat'`` puts the flat tool first among the initial points; ``'random'``
            uses Sobol points only.
        trust_region: optimise the acquisition in a TuRBO-1 trust region around the best.
        num_restarts: starting points of ``optimize_acqf``'s gradient ascent.
        raw_samples: random points ``optimize_acqf`` chooses its starting points from.
        max_points: the GP sees at most this many designs (the best ones; cost is cubic).

    """

    batch: int = 16
    init_points: int = 32
    init: str = 'flat'
    trust_region: bool = False
    num_restarts: int = 4
    raw_samples: int = 256
    max_points: int = 1000

    def validate(self) -> None:
        """Raise ValueError for settings the method cannot run with."""
        if not 1 <= self.batch <= 256:
            raise ValueError(f'batch must be in [1, 256], got {self.batch}')
        if not 2 <= self.init_points <= 4096:
            raise ValueError(f'init_points must be in [2, 4096], got {self.init_points}')
        if self.init not in INITS:
            raise ValueError(f"init must be 'flat' or 'random', got {self.init!r}")
        if not 1 <= self.num_restarts <= 64 or not 1 <= self.raw_samples <= 8192:
            raise ValueError('num_restarts must be in [1, 64] and raw_samples in [1, 8192]')
        if self.max_points < self.init_points:
            raise ValueError(f'max_points must be >= init_points, got {self.max_points}')


#: TuRBO-1's trust-region constants (Eriksson et al. 2019, Section 3): initial, smallest and
#: largest side of the box in unit coordinates, and the successes / failures that resize it.
TR_LENGTH, TR_MIN, TR_MAX, TR_SUCCESS = 0.8, 0.5 ** 7, 1.6, 3
#: Quasi-Monte Carlo samples of q-LogNEI's posterior (BoTorch's default for q-batches).
MC_SAMPLES = 128


@dataclass
class BOState:
    """State of BO.

    Attributes:
        task: the task.
        options: the settings.
        rng: the run's generator (Sobol scrambling and the acquisition's seeds).
        init_u: initial points not yet asked ``[k, D]`` (unit coordinates).
        u: every design told so far ``[n, D]`` (unit coordinates).
        energies: their energies ``[n]``.
        length: trust-region side (``trust_region`` only).
        successes: consecutive batches that improved the best (trust region).
        failures: consecutive batches that did not (trust region).
        since: index into ``u`` of the trust region's current start: a collapsed region
            restarts from fresh Sobol points and a GP of the designs told since.
        fallbacks: batches drawn uniformly in the box because the GP fit or the acquisition
            failed (numerical trouble on near-duplicate designs).

    """

    task: Task
    options: BOOptions
    rng: np.random.Generator = field(repr=False)
    init_u: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    u: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    energies: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    length: float = TR_LENGTH
    successes: int = 0
    failures: int = 0
    since: int = 0
    fallbacks: int = 0


def _sobol(dim: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """Return ``n`` scrambled Sobol points of ``[0, 1]^dim`` seeded from ``rng``."""
    import torch  # noqa: PLC0415

    sobol = torch.quasirandom.SobolEngine(dim, scramble=True, seed=int(rng.integers(2 ** 31)))
    return sobol.draw(n, dtype=torch.float64).numpy()


def bo_init(task: Task, options: BOOptions, seed: int) -> BOState:
    """Draw the scrambled Sobol initial points (the flat tool first with ``init='flat'``)."""
    options.validate()
    rng = np.random.default_rng(seed)
    init_u = _sobol(task.design_dim, options.init_points, rng)
    if options.init == 'flat':
        init_u[0] = to_unit(task, task.flat_design(1)[0])
    d = task.design_dim
    return BOState(task, options, rng, init_u, np.zeros((0, d)), np.zeros(0))


def _fit_gp(u: np.ndarray, energies: np.ndarray):
    """Fit a GP with ARD to ``-energies`` (BoTorch maximises) at ``u [n, D]``."""
    import torch  # noqa: PLC0415
    from botorch.fit import fit_gpytorch_mll  # noqa: PLC0415
    from botorch.models import SingleTaskGP  # noqa: PLC0415
    from botorch.models.transforms.outcome import Standardize  # noqa: PLC0415
    from gpytorch.mlls import ExactMarginalLogLikelihood  # noqa: PLC0415

    x = torch.as_tensor(u, dtype=torch.float64)
    y = -torch.as_tensor(energies, dtype=torch.float64).reshape(-1, 1)
    gp = SingleTaskGP(x, y, outcome_transform=Standardize(m=1))
    fit_gpytorch_mll(ExactMarginalLogLikelihood(gp.likelihood, gp))
    return gp, x


def _trust_box(best_u: np.ndarray, length: float, gp) -> tuple[np.ndarray, np.ndarray]:
    """TuRBO-1's box (lower ``[D]``, upper ``[D]``) of side ``length`` around ``best_u``.

    The sides are scaled by the GP's ARD lengthscales over their geometric mean.
    """
    ls = gp.covar_module.lengthscale.detach().numpy().reshape(-1)
    ls = ls / np.prod(ls) ** (1.0 / len(ls))
    half = length * ls / 2.0
    return np.clip(best_u - half, 0.0, 1.0), np.clip(best_u + half, 0.0, 1.0)


def _numerical_failures() -> tuple[type[Exception], ...]:
    """Return the errors of a GP fit or an acquisition on ill-conditioned data."""
    import torch  # noqa: PLC0415
    from botorch.exceptions.errors import (  # noqa: PLC0415
        CandidateGenerationError,
        ModelFittingError,
        OptimizationGradientError,
    )
    from linear_operator.utils.errors import NotPSDError  # noqa: PLC0415

    return (ModelFittingError, CandidateGenerationError, OptimizationGradientError,
            NotPSDError, torch.linalg.LinAlgError)


def bo_ask(state: BOState, n: int) -> np.ndarray:
    """Return the next initial points, else the batch maximising q-LogNEI under the GP."""
    import torch  # noqa: PLC0415
    from botorch.acquisition.logei import qLogNoisyExpectedImprovement  # noqa: PLC0415
    from botorch.optim import optimize_acqf  # noqa: PLC0415
    from botorch.sampling import SobolQMCNormalSampler  # noqa: PLC0415

    o = state.options
    if len(state.init_u):
        k = min(o.batch, n, len(state.init_u))
        return from_unit(state.task, state.init_u[:k])
    u, energies = state.u[state.since:], state.energies[state.since:]
    keep = np.argsort(energies, kind='stable')[:o.max_points]
    seed_mc, seed_torch = (int(s) for s in state.rng.integers(2 ** 31, size=2))
    bounds = np.stack([np.zeros(state.task.design_dim), np.ones(state.task.design_dim)])
    # optimize_acqf draws from torch's global generator (its choice of starting points); goals
    # run in threads side by side, so one ask at a time seeds and uses it, and each run
    # repeats under its own seed.
    try:
        with _TORCH_RNG, torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed_torch)
            gp, x = _fit_gp(u[keep], energies[keep])
            if o.trust_region:
                bounds = np.stack(_trust_box(u[keep][0], state.length, gp))
            acq = qLogNoisyExpectedImprovement(
                gp, x, prune_baseline=True,
                sampler=SobolQMCNormalSampler(torch.Size([MC_SAMPLES]), seed=seed_mc))
            cand, _ = optimize_acqf(acq, torch.as_tensor(bounds), q=min(o.batch, n),
                                    num_restarts=o.num_restarts, raw_samples=o.raw_samples,
                                    options={'seed': seed_torch})
    except _numerical_failures():  # the GP or the acquisition failed: a uniform batch
        state.fallbacks += 1
        return from_unit(state.task, state.rng.uniform(bounds[0], bounds[1],
                                                       (min(o.batch, n), len(bounds[0]))))
    return from_unit(state.task, cand.detach().numpy())


def bo_tell(state: BOState, designs: np.ndarray, energies: np.ndarray,
            grads: np.ndarray | None = None) -> BOState:
    """Add the batch to the data; resize the trust region after a GP batch."""
    u = to_unit(state.task, designs)
    from_init = len(state.init_u) > 0
    if from_init:
        state.init_u = state.init_u[len(designs):]
    elif state.options.trust_region:
        best = float(state.energies[state.since:].min())
        if float(np.min(energies)) < best - 1e-3 * abs(best):
            state.successes, state.failures = state.successes + 1, 0
        else:
            state.successes, state.failures = 0, state.failures + 1
        failure_tol = int(np.ceil(max(4.0 / state.options.batch,
                                      state.task.design_dim / state.options.batch)))
        if state.successes >= TR_SUCCESS:
            state.length, state.successes = min(2.0 * state.length, TR_MAX), 0
        elif state.failures >= failure_tol:
            state.length, state.failures = state.length / 2.0, 0
        if state.length < TR_MIN:  # a collapsed region restarts: fresh points, a new GP
            state.length, state.successes, state.failures = TR_LENGTH, 0, 0
            state.since = len(state.u) + len(designs)
            state.init_u = _sobol(state.task.design_dim, state.options.init_points, state.rng)
    state.u = np.concatenate([state.u, u])
    state.energies = np.concatenate([state.energies, np.asarray(energies, np.float64)])
    return state
