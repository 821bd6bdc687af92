"""The peers (CMA-ES, BO) and diffusion_refine without ROS: analytic cases, budgets, seeds."""

from __future__ import annotations

import numpy as np
import pytest

from diffdesign_ros.optim import RunSpec, get_method, parse_options, peers, run_optimization
from diffdesign_ros.optim.refine import RefineOptions, cma_start
from diffdesign_ros.optim.run import InvalidOptions, check_goal
from diffdesign_ros.physics.tasks import load_task

TASK = load_task('contain')
SPAN = TASK.upper - TASK.lower
#: The minimum of the analytic energy, inside the bounds, away from the flat tool.
TARGET = TASK.lower + np.linspace(0.2, 0.8, TASK.design_dim) * SPAN


def sphere(designs: np.ndarray, iteration: int):
    """Return a smooth energy: squared distance to TARGET in unit coordinates, and the calls."""
    return (((designs - TARGET) / SPAN) ** 2).sum(1), len(designs)


def sphere_grad(designs: np.ndarray, iteration: int):
    """Return the sphere's energies, gradients in design units and the calls."""
    e, n = sphere(designs, iteration)
    return e, 2 * (designs - TARGET) / SPAN ** 2, n


class Batches:
    """Observer that keeps each candidate batch and the calls of each energy batch."""

    def __init__(self) -> None:
        """Start empty."""
        self.designs, self.calls, self.grad_calls = [], [], []

    def on_candidates(self, b):
        """Keep the designs."""
        self.designs.append(b.designs)

    def on_energies(self, b):
        """Keep the calls."""
        self.calls.append(b.simulator_calls)
        self.grad_calls.append(b.gradient_calls)

    def on_iteration(self, p):
        """Nothing to keep."""

    def on_result(self, r):
        """Nothing to keep."""


def _run(method: str, budget: int, seed: int = 0, **options):
    log = Batches()
    spec = RunSpec(task='contain', method=method, budget=budget, seed=seed, options=options)
    return run_optimization(spec, TASK, sphere, evaluate_grad=sphere_grad,
                            observers=(log,)), log


@pytest.mark.parametrize('method, budget, options, factor', [
    ('cmaes', 640, {}, 0.2),
    ('cmaes', 640, {'init': 'random'}, 0.2),
    ('bo', 80, {'init_points': 32, 'batch': 16}, 0.3),
    ('bo', 80, {'init_points': 32, 'batch': 16, 'trust_region': True}, 0.3),
])
def test_peers_improve_on_a_smooth_function_and_respect_the_bounds(method, budget, options,
                                                                   factor):
    res, log = _run(method, budget, seed=1, **options)
    rnd, _ = _run('random', budget, seed=1)
    assert res.status == 'succeeded' and res.calls_used == budget
    for d in log.designs:
        TASK.validate_designs(d)  # never outside the bounds
    # a method that learned nothing does no better than random search at the same budget
    assert res.best_energy < factor * rnd.best_energy, (res.best_energy, rnd.best_energy)
    first = sphere(log.designs[0], 0)[0].min()
    assert res.best_energy < factor * first  # it improved on its own first batch


@pytest.mark.parametrize('method, options, sizes', [
    ('cmaes', {'population': 16}, [16, 16, 16, 2]),
    ('bo', {'init_points': 20, 'batch': 16}, [16, 4, 16, 14]),
])
def test_peers_spend_the_budget_exactly(method, options, sizes):
    res, log = _run(method, 50, **options)
    assert res.calls_used == 50 and [len(d) for d in log.designs] == sizes
    assert log.calls == sizes


def test_cmaes_repeats_under_a_seed_whatever_numpy_global_state_is():
    a, la = _run('cmaes', 96, seed=5)
    np.random.seed(123)  # pycma would draw from here without the run's own generator
    np.random.standard_normal(1000)
    b, lb = _run('cmaes', 96, seed=5)
    c, _ = _run('cmaes', 96, seed=6)
    for x, y in zip(la.designs, lb.designs, strict=True):
        np.testing.assert_array_equal(x, y)
    assert a.best_energy == b.best_energy != c.best_energy


def test_bo_repeats_under_a_seed():
    a, la = _run('bo', 40, seed=2, init_points=16, batch=8)
    b, lb = _run('bo', 40, seed=2, init_points=16, batch=8)
    for x, y in zip(la.designs, lb.designs, strict=True):
        np.testing.assert_array_equal(x, y)
    assert a.best_energy == b.best_energy


def test_cmaes_from_flat_starts_at_the_flat_tool():
    _, log = _run('cmaes', 16, sigma0=0.01)
    np.testing.assert_allclose(log.designs[0].mean(0), TASK.flat_design(1)[0],
                               atol=0.02 * SPAN.max())


@pytest.mark.parametrize('method, bad', [
    ('cmaes', {'population': 2}), ('cmaes', {'sigma0': 0.0}), ('cmaes', {'sigma0': 2.0}),
    ('cmaes', {'init': 'centre'}), ('cmaes', {'restarts': -1}), ('bo', {'batch': 0}),
    ('bo', {'init_points': 1}), ('bo', {'init': 'zeros'}), ('bo', {'trust_region': 1}),
    ('bo', {'max_points': 8, 'init_points': 16}),
    ('diffusion_refine', {'samples': 0}), ('diffusion_refine', {'refiner': 'bfgs'}),
    ('diffusion_refine', {'guidance': 'linear'}), ('diffusion_refine', {'elite': 1}),
    ('diffusion_refine', {'population': 1}), ('diffusion_refine', {'refiner': 'adam', 'lr': 0.0}),
    ('diffusion_refine', {'rounds': 1}), ('diffusion_refine', {'elite': 40, 'samples': 32}),
    ('diffusion_refine', {'min_sigma': 2.0}), ('cmaes', {'max_population': 8}),
])
def test_bad_options_are_refused(method, bad):
    with pytest.raises(ValueError):
        parse_options(get_method(method), bad)


def test_refine_first_batch_is_the_priors_samples_under_the_same_seed():
    _, ps = _run('diffusion_ps', 16, seed=3)
    _, ref = _run('diffusion_refine', 48, seed=3, samples=16)
    np.testing.assert_array_equal(ref.designs[0], ps.designs[0])
    # the local search then starts at the prior's best design
    best = ps.designs[0][np.argmin(sphere(ps.designs[0], 0)[0])]
    u = (ref.designs[1] - TASK.lower) / SPAN
    assert np.linalg.norm(u.mean(0) - (best - TASK.lower) / SPAN) < np.linalg.norm(
        u.mean(0) - 0.5)


@pytest.mark.parametrize('refiner, grad_calls', [('cmaes', 0), ('adam', 100 - 32)])
def test_refine_budget_counts_every_energy_and_gradient_call(refiner, grad_calls):
    res, log = _run('diffusion_refine', 100, seed=0, samples=32, refiner=refiner, batch=8)
    assert res.calls_used == sum(log.calls) == 100
    assert res.gradient_calls == sum(log.grad_calls) == grad_calls
    assert [len(d) for d in log.designs[:2]] == [16, 16]  # the prior's two rounds


def test_refine_improves_on_its_prior_samples():
    ps, _ = _run('diffusion_ps', 32, seed=4)
    ref, _ = _run('diffusion_refine', 160, seed=4, samples=32)
    assert ref.best_energy < 0.7 * ps.best_energy


def test_cma_start_is_the_best_design_and_the_elites_spread():
    opts = RefineOptions(elite=3, sigma_scale=1.0, min_sigma=0.01)
    u = np.full((5, TASK.design_dim), 0.5)
    u[:, 0] = [0.1, 0.3, 0.5, 0.7, 0.9]
    energies = np.array([3.0, 0.0, 1.0, 2.0, 4.0])  # elites: rows 1, 2, 3
    x0, sigma0, stds = cma_start(TASK, TASK.lower + u * SPAN, energies, opts)
    np.testing.assert_allclose(x0, u[1])
    std0 = np.std([0.3, 0.5, 0.7])
    rms = std0 / np.sqrt(TASK.design_dim)
    assert sigma0 == pytest.approx(rms)
    assert stds[0] == pytest.approx(std0 / rms) and np.all(stds[1:] == 0.1)
    same = np.tile(u[1], (5, 1))  # no spread: the floor
    assert cma_start(TASK, TASK.lower + same * SPAN, energies, opts)[1] == 0.01


def test_cmaes_restarts_double_the_population_up_to_its_cap_then_end_the_run():
    log = Batches()
    flat = lambda x, _i: (np.zeros(len(x)), len(x))  # noqa: E731 - pycma stops on flat fitness
    spec = RunSpec(task='contain', method='cmaes', budget=2000, seed=0,
                   options={'population': 16, 'restarts': 2, 'max_population': 24})
    res = run_optimization(spec, TASK, flat, observers=(log,))
    sizes = [len(d) for d in log.designs]
    assert res.status == 'succeeded' and 'method finished' in res.message  # ended by itself
    assert res.calls_used == sum(sizes) < 2000
    # pycma stops on flat fitness, restarts twice (16 doubled, capped at 24), then the run ends
    assert sizes[0] == 16 and len(sizes) >= 3 and sizes[1:] == [24] * (len(sizes) - 1)
    opts = parse_options(get_method('cmaes'), spec.options)
    assert get_method('cmaes').batch_size(opts) == 24  # what the goal check compares
    with pytest.raises(InvalidOptions, match='max_batch is 20'):
        check_goal('contain', (), '', 'cmaes', 100, '{"restarts": 2, "max_population": 24}', 0,
                   max_batch=20)


def test_peers_keep_to_the_bounds_when_the_optimum_lies_outside():
    far = TASK.upper + SPAN  # beyond every upper bound: the best designs press against it

    def outside(x, _i):
        return (((x - far) / SPAN) ** 2).sum(1), len(x)

    for method, budget in (('cmaes', 320), ('bo', 64)):
        log = Batches()
        spec = RunSpec(task='contain', method=method, budget=budget, seed=0,
                       options={'init_points': 32} if method == 'bo' else {})
        res = run_optimization(spec, TASK, outside, observers=(log,))
        for d in log.designs:
            TASK.validate_designs(d)
        u = (res.best_design - TASK.lower) / SPAN  # random search's best: mean 0.67-0.70
        assert u.mean() > 0.85 and u.min() > 0.5, (method, u)


def test_trust_region_grows_after_successes_shrinks_after_failures_and_restarts():
    task = load_task('contain')  # D = 16, batch 16: a failure tolerance of 1 batch
    state = peers.bo_init(task, peers.BOOptions(init_points=4, batch=16, trust_region=True), 0)
    rng = np.random.default_rng(0)

    def tell(energy: float) -> None:
        x = rng.uniform(task.lower, task.upper, (16, task.design_dim))
        peers.bo_tell(state, x, np.full(16, energy))

    peers.bo_tell(state, peers.from_unit(task, state.init_u), np.full(4, -0.1))  # the Sobol
    assert state.length == peers.TR_LENGTH and len(state.init_u) == 0
    for e in (-0.2, -0.3, -0.4):  # three successes: the side doubles
        tell(e)
    assert state.length == 2 * peers.TR_LENGTH and state.successes == 0
    tell(-0.4)  # no improvement of 1e-3: a failure halves it
    assert state.length == peers.TR_LENGTH
    while state.length != peers.TR_LENGTH or not len(state.init_u):
        tell(-0.4)  # failures until the side falls under TR_MIN: a restart
    assert len(state.init_u) == 4 and state.since == len(state.u)  # fresh points, new GP data
    assert state.length == peers.TR_LENGTH and state.failures == 0


def test_a_failed_gp_fit_gives_a_uniform_batch_in_the_box(monkeypatch):
    from botorch.exceptions.errors import ModelFittingError

    def fail(*_a):
        raise ModelFittingError('all attempts to fit the model have failed')

    monkeypatch.setattr(peers, '_fit_gp', fail)
    state = peers.bo_init(TASK, peers.BOOptions(init_points=4, batch=8), 0)
    x = peers.from_unit(TASK, state.init_u)
    peers.bo_tell(state, x, sphere(x, 0)[0])
    batch = peers.bo_ask(state, 100)
    assert batch.shape == (8, TASK.design_dim) and state.fallbacks == 1
    TASK.validate_designs(batch)


def test_bo_goals_in_threads_side_by_side_repeat_their_own_runs():
    import threading

    out = {}

    def go(key, seed):
        out[key] = _run('bo', 40, seed=seed, init_points=16, batch=8)[1].designs

    threads = [threading.Thread(target=go, args=(k, s)) for k, s in (('a', 2), ('b', 3))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    alone = _run('bo', 40, seed=2, init_points=16, batch=8)[1].designs
    for x, y in zip(out['a'], alone, strict=True):
        np.testing.assert_array_equal(x, y)
