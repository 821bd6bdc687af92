"""Design optimisers behind one ask/tell contract, and the registry the design server uses.

Every method is a pair of pure functions over an explicit state (optax style):

* ``init(task, options, seed) -> State``
* ``ask(state, n) -> designs [n, D]``: at most ``n`` candidates (``n`` = calls left);
* ``tell(state, designs [B, D], energies [B], grads [B, D] | None) -> State``.

Energies are costs (lower is better). One rollout of one design is one simulator call, so a
batch of B candidates spends B calls of the budget (see :mod:`diffdesign_ros.optim.run`); a
method with ``needs_gradient`` (Adam) gets ``dE/dx`` too, one gradient evaluation counting as
one call; energy-guided diffusion asks for gradients on some asks only (``wants_gradient``).
An empty ask ends the run (a method that has nothing more to propose). The diffusion methods
(:mod:`diffdesign_ros.optim.diffusion_method`) are registered the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from diffdesign_ros.physics.tasks import Task


def _initial_designs(task: Task, init: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """``'flat'`` (the flat tool, data collection) or ``'random'`` (uniform, evaluation)."""
    if init == 'flat':
        return task.flat_design(n)
    if init == 'random':
        return rng.uniform(task.lower, task.upper, size=(n, task.design_dim))
    raise ValueError(f"init must be 'flat' or 'random', got {init!r}")


# ------------------------------------------------------------------------------------- CEM
@dataclass(frozen=True)
class CEMOptions:
    """Cross-entropy method settings (a diagonal Gaussian refit to the elites).

    Attributes:
        population: candidates per iteration (the last iteration may have fewer).
        elite_frac: fraction of each population refit to (at least one design).
        init_std: initial standard deviation as a fraction of each parameter's range.
        min_std: floor of the standard deviation, fraction of the range.
        smoothing: weight of the new fit in the mean/std update (1 = no smoothing).
        init: initial mean, ``'flat'`` (the flat tool) or ``'random'`` (uniform draw).

    """

    population: int = 16
    elite_frac: float = 0.25
    init_std: float = 0.25
    min_std: float = 0.02
    smoothing: float = 0.8
    init: str = 'random'

    def validate(self) -> None:
        """Raise ValueError for settings the method cannot run with."""
        if self.population < 2:
            raise ValueError(f'population must be >= 2, got {self.population}')
        if not 0 < self.elite_frac <= 1:
            raise ValueError(f'elite_frac must be in (0, 1], got {self.elite_frac}')
        if not 0 < self.init_std <= 1 or not 0 <= self.min_std <= self.init_std:
            raise ValueError('need 0 <= min_std <= init_std <= 1 (fractions of the range)')
        if not 0 < self.smoothing <= 1:
            raise ValueError(f'smoothing must be in (0, 1], got {self.smoothing}')


@dataclass
class CEMState:
    """State of CEM.

    Attributes:
        task: the task being optimised.
        options: the settings.
        mean: sampling mean, ``[D]``.
        std: sampling standard deviation, ``[D]``.
        rng: the run's random generator (advanced by ``ask``).

    """

    task: Task
    options: CEMOptions
    mean: np.ndarray
    std: np.ndarray
    rng: np.random.Generator


def cem_init(task: Task, options: CEMOptions, seed: int) -> CEMState:
    """Start CEM at the flat tool or a uniform random design, std = init_std x range."""
    options.validate()
    rng = np.random.default_rng(seed)
    mean = _initial_designs(task, options.init, 1, rng)[0]
    return CEMState(task, options, mean, options.init_std * (task.upper - task.lower), rng)


def cem_ask(state: CEMState, n: int) -> np.ndarray:
    """Sample ``min(population, n)`` designs from N(mean, std^2), clipped to the bounds.

    Clipping is the method's own box constraint on its proposals (bounds are hard in the
    simulator); user-supplied designs are never clipped.
    """
    t, size = state.task, min(state.options.population, n)
    x = state.mean + state.std * state.rng.standard_normal((size, t.design_dim))
    return np.clip(x, t.lower, t.upper)


def cem_tell(state: CEMState, designs: np.ndarray, energies: np.ndarray,
             grads: np.ndarray | None = None) -> CEMState:
    """Refit the Gaussian to the lowest-energy ``elite_frac`` of the batch, with smoothing."""
    o, t = state.options, state.task
    n_elite = max(1, int(round(o.elite_frac * len(energies))))
    elite = designs[np.argsort(energies, kind='stable')[:n_elite]]
    floor = o.min_std * (t.upper - t.lower)
    a = o.smoothing
    mean = a * elite.mean(0) + (1 - a) * state.mean
    std = np.maximum(a * elite.std(0) + (1 - a) * state.std, floor)
    return dataclasses.replace(state, mean=mean, std=std)


# ---------------------------------------------------------------------------- random search
@dataclass(frozen=True)
class RandomOptions:
    """Random search settings.

    Attributes:
        batch: designs drawn uniformly within the bounds per iteration.

    """

    batch: int = 16

    def validate(self) -> None:
        """Raise ValueError for settings the method cannot run with."""
        if self.batch < 1:
            raise ValueError(f'batch must be >= 1, got {self.batch}')


@dataclass
class RandomState:
    """State of random search: the task, settings and the run's random generator."""

    task: Task
    options: RandomOptions
    rng: np.random.Generator = field(repr=False)


def random_init(task: Task, options: RandomOptions, seed: int) -> RandomState:
    """Start random search."""
    options.validate()
    return RandomState(task, options, np.random.default_rng(seed))


def random_ask(state: RandomState, n: int) -> np.ndarray:
    """Draw ``min(batch, n)`` designs uniformly within the bounds."""
    t = state.task
    return state.rng.uniform(t.lower, t.upper, size=(min(state.options.batch, n), t.design_dim))


def random_tell(state: RandomState, designs: np.ndarray, energies: np.ndarray,
                grads: np.ndarray | None = None) -> RandomState:
    """Random search learns nothing from energies."""
    return state


# ------------------------------------------------------------------------------------ Adam
@dataclass(frozen=True)
class AdamOptions:
    """Adam on a simulator's design gradients (``torch.optim.Adam``), projected.

    Attributes:
        batch: designs optimised side by side (independent runs; one call each per step).
        lr: learning rate [design units, rad for joint angles].
        beta1: first-moment decay.
        beta2: second-moment decay.
        init: start designs, ``'random'`` (uniform, evaluation) or ``'flat'`` (data).

    """

    batch: int = 8
    lr: float = 0.03
    beta1: float = 0.9
    beta2: float = 0.999
    init: str = 'random'

    def validate(self) -> None:
        """Raise ValueError for settings the method cannot run with."""
        if self.batch < 1:
            raise ValueError(f'batch must be >= 1, got {self.batch}')
        if not self.lr > 0:
            raise ValueError(f'lr must be > 0, got {self.lr}')
        if not (0 <= self.beta1 < 1 and 0 <= self.beta2 < 1):
            raise ValueError('beta1 and beta2 must be in [0, 1)')


@dataclass
class AdamState:
    """State of Adam: the designs being optimised ``x [batch, D]`` and torch's optimiser."""

    task: Task
    options: AdamOptions
    x: Any  # torch.Tensor [batch, D], requires_grad
    optimizer: Any  # torch.optim.Adam over x


def adam_from(task: Task, options: AdamOptions, x0: np.ndarray) -> AdamState:
    """Start Adam at the designs ``x0 [batch, D]`` (float64, torch's optimiser over them)."""
    import torch  # noqa: PLC0415

    x = torch.tensor(np.asarray(x0, np.float64), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([x], lr=options.lr, betas=(options.beta1, options.beta2))
    return AdamState(task, options, x, opt)


def adam_init(task: Task, options: AdamOptions, seed: int) -> AdamState:
    """Start ``batch`` designs at the flat tool or uniformly within the bounds."""
    options.validate()
    x0 = _initial_designs(task, options.init, options.batch, np.random.default_rng(seed))
    return adam_from(task, options, x0)


def adam_ask(state: AdamState, n: int) -> np.ndarray:
    """Return the current designs (the first ``n`` of them if fewer calls are left)."""
    return state.x.detach().numpy()[:n].copy()


def adam_tell(state: AdamState, designs: np.ndarray, energies: np.ndarray,
              grads: np.ndarray | None = None) -> AdamState:
    """One Adam step on ``dE/dx`` (rows not evaluated get no gradient), then project.

    Projection onto the box bounds keeps every proposal valid (bounds are hard constraints).
    """
    import torch  # noqa: PLC0415

    if grads is None:
        raise ValueError('adam needs gradients (a backend with energy_and_grad: learned or '
                         'ground_truth)')
    g = torch.zeros_like(state.x)
    g[:len(grads)] = torch.as_tensor(np.asarray(grads, np.float64))
    state.optimizer.zero_grad(set_to_none=False)
    state.x.grad = g
    state.optimizer.step()
    t = state.task
    with torch.no_grad():
        state.x.copy_(torch.clamp(state.x, torch.as_tensor(t.lower), torch.as_tensor(t.upper)))
    return state


# --------------------------------------------------------------------------------- registry
@dataclass(frozen=True)
class Method:
    """One optimiser of the registry: its options type and its ask/tell functions."""

    name: str
    options_type: type
    init: Callable[[Task, Any, int], Any]
    ask: Callable[[Any, int], np.ndarray]
    tell: Callable[..., Any]
    description: str = ''
    needs_gradient: bool = False
    #: ``wants_gradient(state) -> bool`` after an ask, for methods that need gradients on some
    #: asks only (energy-guided diffusion); None: ``needs_gradient`` decides every ask.
    wants_gradient: Callable[[Any], bool] | None = None
    #: ``gradient_needed(options) -> bool``: whether a run with these options asks for any.
    gradient_needed: Callable[[Any], bool] | None = None
    #: Name of the options field that sets the largest batch the method asks for.
    batch_field: str = 'batch'

    def batch_size(self, options) -> int:
        """Largest batch of designs a run with ``options`` (the parsed dataclass) asks for."""
        return int(getattr(options, self.batch_field))

    def uses_gradient(self, options) -> bool:
        """Whether a run with ``options`` (the parsed dataclass) needs an evaluate_grad."""
        return self.needs_gradient or bool(self.gradient_needed and self.gradient_needed(options))

    def asks_gradient(self, state) -> bool:
        """Whether the batch just asked for needs gradients."""
        if self.wants_gradient is not None:
            return bool(self.wants_gradient(state))
        return self.needs_gradient


METHODS: dict[str, Method] = {
    'cem': Method('cem', CEMOptions, cem_init, cem_ask, cem_tell,
                  'cross-entropy method, diagonal Gaussian over the design',
                  batch_field='population'),
    'random': Method('random', RandomOptions, random_init, random_ask, random_tell,
                     'uniform random search within the bounds'),
    'adam': Method('adam', AdamOptions, adam_init, adam_ask, adam_tell,
                   'Adam on dE/dx (learned or ground-truth gradients)',
                   needs_gradient=True),
}


def _register_diffusion() -> None:
    from diffdesign_ros.optim import diffusion_method as dm  # noqa: PLC0415

    common = dict(wants_gradient=dm.diffusion_wants_gradient, gradient_needed=dm.gradient_needed)
    METHODS['diffusion'] = Method(
        'diffusion', dm.DiffusionOptions, dm.diffusion_init, dm.diffusion_ask, dm.diffusion_tell,
        'samples of the diffusion prior, classifier-free guidance (optional energy guidance)',
        **common)
    METHODS['diffusion_ps'] = Method(
        'diffusion_ps', dm.DiffusionPSOptions, dm.diffusion_ps_init, dm.diffusion_ask,
        dm.diffusion_tell, 'diffusion prior with particle sampling of its base distribution '
        '(Algorithm 1)', batch_field='particles', **common)


_register_diffusion()


def _register_peers() -> None:
    from diffdesign_ros.optim import peers  # noqa: PLC0415

    METHODS['cmaes'] = Method(
        'cmaes', peers.CMAESOptions, peers.cmaes_init, peers.cmaes_ask, peers.cmaes_tell,
        'CMA-ES (pycma) in unit coordinates over the bounds, IPOP restarts',
        batch_field='largest_batch')
    METHODS['bo'] = Method(
        'bo', peers.BOOptions, peers.bo_init, peers.bo_ask, peers.bo_tell,
        'Bayesian optimisation (BoTorch): GP with ARD, q-LogNEI batches, optional trust region')
    from diffdesign_ros.optim import refine  # noqa: PLC0415

    METHODS['diffusion_refine'] = Method(
        'diffusion_refine', refine.RefineOptions, refine.refine_init, refine.refine_ask,
        refine.refine_tell, "the prior's particle samples, then a local search (CMA-ES or Adam)",
        wants_gradient=refine.refine_wants_gradient, gradient_needed=refine.gradient_needed,
        batch_field='largest_batch')


_register_peers()


def get_method(name: str) -> Method:
    """Look a method up by name; ValueError listing the known ones otherwise."""
    if name not in METHODS:
        raise ValueError(f'unknown method {name!r}; known methods: {", ".join(sorted(METHODS))}')
    return METHODS[name]


def flat_start(name: str, options: dict | None) -> dict:
    """Return ``options`` with ``init: 'flat'`` where method ``name`` has ``init`` unset.

    Runs from the flat tool, as the paper's training data are (campaigns, cold starts).
    """
    out = dict(options or {})
    if 'init' in {f.name for f in dataclasses.fields(get_method(name).options_type)}:
        out.setdefault('init', 'flat')
    return out


def parse_options(method: Method, options: dict | None):
    """Build ``method``'s options dataclass from a dict; ValueError for unknown keys/types."""
    options = dict(options or {})
    fields = {f.name: f for f in dataclasses.fields(method.options_type)}
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise ValueError(f'unknown option(s) {", ".join(unknown)} for method {method.name!r}; '
                         f'known: {", ".join(sorted(fields))}')
    typed = {}
    for key, value in options.items():
        want = type(fields[key].default)
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, want) or isinstance(value, bool) != (want is bool):
            raise ValueError(f'option {key!r} of method {method.name!r} must be '
                             f'{want.__name__}, got {value!r}')
        typed[key] = value
    opts = method.options_type(**typed)
    opts.validate()
    return opts
