"""The diffusion methods through the run loop: budgets, particle sampling, energy guidance."""

import numpy as np
import pytest

from diffdesign_ros.diffusion.prior import PriorError
from diffdesign_ros.optim.methods import get_method, parse_options
from diffdesign_ros.optim.run import RunSpec, run_optimization
from diffdesign_ros.physics.tasks import load_task


class _Log:
    def __init__(self):
        self.batches, self.grads = [], []

    def on_candidates(self, b):
        self.batches.append(b.designs)

    def on_energies(self, b):
        self.grads.append(b.gradient_calls)

    def on_iteration(self, p):
        pass

    def on_result(self, r):
        pass


def _energy(task):
    """Return an analytic energy and its gradient, minimum at u = 0.6 on every parameter."""
    target = task.lower + 0.8 * (task.upper - task.lower)

    def energy(x):
        return ((np.asarray(x) - target) ** 2).sum(1)

    def grad(x):
        return 2 * (np.asarray(x) - target)

    return energy, grad


def _run(method, budget, options, weights, seed=0):
    task = load_task('contain')
    energy, grad = _energy(task)
    log = _Log()
    spec = RunSpec(task='contain', method=method, budget=budget, seed=seed,
                   options={'weights': str(weights), **options})
    result = run_optimization(
        spec, task, lambda x, _i: (energy(x), len(x)),
        evaluate_grad=lambda x, _i: (energy(x), grad(x), len(x)), observers=(log,))
    return result, log


def test_diffusion_spends_exactly_its_budget_with_valid_designs(two_mode_prior_file):
    result, log = _run('diffusion', 40, {'batch': 16, 'steps': 8}, two_mode_prior_file)
    assert result.status == 'succeeded' and result.calls_used == 40
    assert [len(b) for b in log.batches] == [16, 16, 8]
    task = load_task('contain')
    for b in log.batches:
        task.validate_designs(b)
    assert not np.array_equal(log.batches[0], log.batches[1])  # fresh base points each batch
    again, log2 = _run('diffusion', 40, {'batch': 16, 'steps': 8}, two_mode_prior_file)
    assert all(np.array_equal(a, b) for a, b in zip(log.batches, log2.batches, strict=True))


def test_the_sampler_option_decodes_with_that_sampler(two_mode_prior_file):
    from diffdesign_ros.diffusion.prior import Prior

    task = load_task('contain')
    prior = Prior.load(two_mode_prior_file)
    for sampler in ('ddim', 'dpm2m'):
        _, log = _run('diffusion', 6, {'batch': 6, 'steps': 8, 'sampler': sampler},
                      two_mode_prior_file)
        want = prior.sample(task, 6, steps=8, sampler=sampler, seed=0)
        np.testing.assert_allclose(log.batches[0], want, atol=1e-9)
    with pytest.raises(ValueError, match='ddim'):
        parse_options(get_method('diffusion'), {'sampler': 'dpm2m', 'guidance': 'linear'})
    with pytest.raises(ValueError, match='unknown sampler'):
        parse_options(get_method('diffusion_ps'), {'sampler': 'heun'})


def test_particle_sampling_rounds_resample_the_archive(two_mode_prior_file):
    opts = {'particles': 8, 'steps': 8, 'sigma': 0.2, 'tau': 0.05}
    result, log = _run('diffusion_ps', 48, opts, two_mode_prior_file)
    assert result.calls_used == 48 and len(log.batches) == 6
    # the control: plain sampling, same seed, budget and batch (fresh base points every batch)
    _, plain = _run('diffusion', 48, {'batch': 8, 'steps': 8}, two_mode_prior_file)
    np.testing.assert_array_equal(log.batches[0], plain.batches[0])  # round 1: the same draw
    energy, _ = _energy(load_task('contain'))
    later = np.mean([energy(b).mean() for b in log.batches[1:]])
    control = np.mean([energy(b).mean() for b in plain.batches[1:]])
    # resampled rounds sit near the archive's good particles: their typical design is better
    # and they are closer together than fresh draws (the two modes are far apart)
    assert later < control - 0.25 * abs(control), (later, control)
    spread = np.mean([b.std(0).mean() for b in log.batches[1:]])
    assert spread < 0.5 * np.mean([b.std(0).mean() for b in plain.batches[1:]])
    done, log_k = _run('diffusion_ps', 100, {**opts, 'rounds': 2}, two_mode_prior_file)
    assert done.calls_used == 16 and len(log_k.batches) == 2  # K rounds, then the run ends


def test_energy_guidance_asks_gradients_at_every_step_and_costs_n_steps_plus_one(
        two_mode_prior_file):
    opts = {'batch': 4, 'steps': 5, 'guidance': 'linear-norm', 'guidance_scale': 0.5}
    result, log = _run('diffusion', 24, opts, two_mode_prior_file)
    assert result.calls_used == 24 and result.gradient_calls == 20
    assert log.grads == [4, 4, 4, 4, 4, 0]  # 5 guided steps, then the final designs
    plain, plain_log = _run('diffusion', 4, {'batch': 4, 'steps': 5}, two_mode_prior_file)
    energy, _ = _energy(load_task('contain'))
    assert energy(log.batches[-1]).mean() < energy(plain_log.batches[-1]).mean()


def test_guidance_driven_past_float_range_ends_the_run_before_a_simulator_sees_it(
        two_mode_prior_file):
    """Finite but huge gradients (a learned model's, 4e24 seen) overflow linear guidance."""
    task = load_task('contain')
    energy, _ = _energy(task)
    seen = []

    def huge(x, _i):
        seen.append(np.asarray(x))
        return energy(x), np.full(np.shape(x), 1e30), len(x)

    spec = RunSpec(task='contain', method='diffusion', budget=24, seed=0,
                   options={'weights': str(two_mode_prior_file), 'batch': 4, 'steps': 5,
                            'guidance': 'linear', 'guidance_scale': 1.0})
    result = run_optimization(spec, task, lambda x, _i: (energy(x), len(x)),
                              evaluate_grad=huge)
    assert result.status == 'method_failed' and 'non-finite design' in result.message
    assert seen and all(np.isfinite(x).all() for x in seen)  # nothing non-finite evaluated
    assert result.calls_used == 4 * len(seen) and np.isfinite(result.best_energy)


def test_bad_options_and_priors_are_refused_before_the_run(two_mode_prior_file, top5_prior_file,
                                                            tmp_path):
    m = get_method('diffusion_ps')
    for bad in ({'guidance': 'quadratic'}, {'cfg_scale': -1.0}, {'percentile': 2.0},
                {'particles': 0}, {'guidance': 'cvx', 'guidance_scale': 2.0}, {'steps': 0}):
        with pytest.raises(ValueError):
            parse_options(m, bad)
    with pytest.raises(PriorError, match='no diffusion prior'):
        _run('diffusion', 8, {}, tmp_path / 'none.pt')
    task = load_task('contain_shift')
    spec = RunSpec(task='contain_shift', method='diffusion', budget=8,
                   options={'weights': str(two_mode_prior_file)})
    with pytest.raises(PriorError, match='trained on contain'):
        run_optimization(spec, task, lambda x, _i: (np.zeros(len(x)), len(x)))
    far = RunSpec(task='contain', goal=(0.64, 0.16), method='diffusion', budget=8,
                  options={'weights': str(two_mode_prior_file)})
    with pytest.raises(PriorError, match='outside the range'):
        run_optimization(far, load_task('contain', goal=(0.64, 0.16)),
                         lambda x, _i: (np.zeros(len(x)), len(x)))
    calls = []  # a prior that learned the best 5 % only, asked for the median
    worse = RunSpec(task='contain', method='diffusion_ps', budget=8,
                    options={'weights': str(top5_prior_file), 'percentile': 0.5})
    with pytest.raises(PriorError, match='percentile 0.5 is outside'):
        run_optimization(worse, load_task('contain'),
                         lambda x, _i: (calls.append(len(x)), (np.zeros(len(x)), len(x)))[1])
    assert calls == []  # refused before any simulator call
    guided = RunSpec(task='contain', method='diffusion', budget=8,
                     options={'weights': str(two_mode_prior_file), 'guidance': 'linear'})
    with pytest.raises(ValueError, match='needs gradients'):
        run_optimization(guided, load_task('contain'), lambda x, _i: (np.zeros(len(x)), len(x)))


def test_options_json_nested_too_deeply_is_a_clear_error():
    from diffdesign_ros.optim.run import parse_options_json

    with pytest.raises(ValueError, match='nested too deeply'):  # within the length limit
        parse_options_json('{"a": ' + '[' * 30000 + ']' * 30000 + '}')
    assert parse_options_json('{"batch": 4}') == {'batch': 4}
