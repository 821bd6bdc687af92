"""The diffusion prior's math against closed forms, and its files and training end to end."""

import numpy as np
import pytest
import torch

from diffdesign_ros.diffusion.denoiser import Cond, MLPConfig, MLPDenoiser
from diffdesign_ros.diffusion.guidance import classifier_free, combine, energy_guided
from diffdesign_ros.diffusion.normalize import DesignScaler, goal_features
from diffdesign_ros.diffusion.particles import Archive, particle_sampling, ps_resample, ps_weights
from diffdesign_ros.diffusion.prior import PERCENTILE_MARGIN, Prior, PriorError
from diffdesign_ros.diffusion.sampling import (
    SAMPLERS,
    ddim_sample,
    dpm_solver_sample,
    get_sampler,
    lambda_grid,
    one_step,
    time_grid,
)
from diffdesign_ros.diffusion.sde import VPSDE, eps_from_score, predict_x0, score_from_eps
from diffdesign_ros.physics.tasks import load_task

SDE = VPSDE()


def _cond(n, dim_goal=(0.0, 0.0)):
    return Cond.repeat(0, dim_goal, True, 0.0, n, dtype=torch.float64)


def test_schedule_reaches_the_standard_normal_and_bad_schedules_are_refused():
    a1 = SDE.alpha(torch.tensor(1.0, dtype=torch.float64)).item()
    assert a1 == pytest.approx(np.exp(-(0.1 + 0.5 * 19.9)), rel=1e-12)
    assert a1 < 1e-4
    with pytest.raises(ValueError, match='alpha_1'):
        VPSDE(beta_min=0.01, beta_max=2.0).validate()  # alpha_1 ~ 0.37: N(0, I) start wrong
    t = torch.linspace(0.01, 1, 50, dtype=torch.float64)
    assert torch.allclose(SDE.t_of_sigma(SDE.sigma(t)), t, atol=1e-9)


def test_forward_sde_matches_the_closed_form_marginal():
    # Euler-Maruyama on dx = -beta_t x dt + sqrt(2 beta_t) dw from a fixed x_0 (Eq. 3).
    gen = torch.Generator().manual_seed(0)
    x0 = torch.tensor([[1.5, -0.5]], dtype=torch.float64)
    n, steps = 20000, 240
    x = x0.repeat(n, 1)
    dt = 0.6 / steps
    for k in range(steps):
        t = torch.full((n,), k * dt, dtype=torch.float64)
        drift, diff = SDE.drift_diffusion(x, t)
        x = x + drift * dt + diff * np.sqrt(dt) * torch.randn(x.shape, generator=gen,
                                                             dtype=torch.float64)
    mean, std = SDE.marginal(x0, torch.tensor([0.6], dtype=torch.float64))
    assert torch.allclose(x.mean(0), mean[0], atol=0.02)
    assert torch.allclose(x.var(0), std[0] ** 2 * torch.ones(2, dtype=torch.float64),
                          rtol=0.04)
    # and the noising function draws from that marginal
    t = torch.full((n,), 0.6, dtype=torch.float64)
    xt = SDE.noise(x0.repeat(n, 1), t, torch.randn((n, 2), generator=gen, dtype=torch.float64))
    assert torch.allclose(xt.mean(0), mean[0], atol=0.015)
    assert torch.allclose(xt.std(0), std[0].expand(2), rtol=0.02)


class _GaussianEps:
    """The exact noise prediction of data ~ N(mu, S): p_t = N(sqrt(a) mu, a S + (1 - a) I)."""

    def __init__(self, mu, cov):
        self.mu, self.cov = mu, cov

    def __call__(self, x, t, cond):
        a = SDE.alpha(t[:1])[0]
        cov_t = a * self.cov + (1 - a) * torch.eye(len(self.mu), dtype=x.dtype)
        score = -torch.linalg.solve(cov_t, (x - a.sqrt() * self.mu).T).T
        return eps_from_score(SDE, score, t)


def test_ddim_with_the_exact_score_reproduces_a_gaussian_data_set():
    mu = torch.tensor([0.7, -0.3, 0.2], dtype=torch.float64)
    a = torch.tensor([[0.3, 0.1, 0.0], [0.0, 0.2, -0.1], [0.05, 0.0, 0.1]], dtype=torch.float64)
    cov = a @ a.T + 0.01 * torch.eye(3, dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    x1 = torch.randn((20000, 3), generator=gen, dtype=torch.float64)
    x0 = ddim_sample(_GaussianEps(mu, cov), SDE, x1, _cond(20000), steps=200)
    assert torch.allclose(x0.mean(0), mu, atol=0.01)
    assert torch.allclose(torch.cov(x0.T), cov, atol=0.006)
    # too few steps is measurably worse: the test can fail
    x0_coarse = ddim_sample(_GaussianEps(mu, cov), SDE, x1, _cond(20000), steps=2)
    assert not torch.allclose(torch.cov(x0_coarse.T), cov, atol=0.006)


def test_dpm_solver_reproduces_a_gaussian_data_set_and_converges_faster_than_ddim():
    mu = torch.tensor([0.7, -0.3, 0.2], dtype=torch.float64)
    a = torch.tensor([[0.3, 0.1, 0.0], [0.0, 0.2, -0.1], [0.05, 0.0, 0.1]], dtype=torch.float64)
    cov = a @ a.T + 0.01 * torch.eye(3, dtype=torch.float64)
    eps = _GaussianEps(mu, cov)
    x1 = torch.randn((20000, 3), generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    x0 = dpm_solver_sample(eps, SDE, x1, _cond(20000), steps=12)
    assert torch.allclose(x0.mean(0), mu, atol=0.01)
    assert torch.allclose(torch.cov(x0.T), cov, atol=0.006)
    # a second-order solver: at equal model evaluations it lands nearer the exact ODE solution
    exact = ddim_sample(eps, SDE, x1[:500], _cond(500), steps=2000)
    for steps in (8, 12):
        err_dpm = (dpm_solver_sample(eps, SDE, x1[:500], _cond(500), steps) - exact).norm(dim=1)
        err_ddim = (ddim_sample(eps, SDE, x1[:500], _cond(500), steps) - exact).norm(dim=1)
        assert err_dpm.mean() < 0.5 * err_ddim.mean(), (steps, err_dpm.mean(), err_ddim.mean())
    assert SAMPLERS['dpm2m'] is dpm_solver_sample and get_sampler('ddim') is ddim_sample
    with pytest.raises(ValueError, match="unknown sampler 'euler'"):
        get_sampler('euler')


def test_the_log_snr_grid_is_uniform_in_lambda_and_ends_at_zero():
    grid = lambda_grid(SDE, 6, 0.005)
    assert len(grid) == 7 and grid[0] == 1.0 and grid[-1] == 0.0
    assert abs(grid[-2] - 0.005) < 1e-9
    lam = -torch.log(SDE.sigma(torch.tensor(grid[:-1], dtype=torch.float64)))
    assert torch.allclose(lam.diff(), lam.diff()[:1].expand(5), rtol=1e-9)
    assert lambda_grid(SDE, 1, 0.005) == [1.0, 0.0]
    for bad in ((0, 0.005), (3, 0.0), (3, 1.0), (2.5, 0.005)):
        with pytest.raises(ValueError):
            lambda_grid(SDE, *bad)


def test_one_step_prediction_inverts_the_noising():
    x0 = torch.randn((5, 4), dtype=torch.float64)
    eps = torch.randn((5, 4), dtype=torch.float64)
    t = torch.full((5,), 0.4, dtype=torch.float64)
    assert torch.allclose(predict_x0(SDE, SDE.noise(x0, t, eps), t, eps), x0, atol=1e-12)
    assert torch.allclose(eps_from_score(SDE, score_from_eps(SDE, eps, t), t), eps)
    with pytest.raises(ValueError, match='steps'):
        time_grid(0)


def _model(dim=3, n_tasks=2, seed=0):
    torch.manual_seed(seed)
    m = MLPDenoiser(MLPConfig(dim=dim, n_tasks=n_tasks, hidden=32, layers=2, embed=16))
    with torch.no_grad():  # non-zero output layer, so conditions matter
        m.out.weight.normal_(0, 0.3)
    return m.double()


def test_classifier_free_guidance_formula_and_scale_zero_is_the_conditional_model():
    m = _model()
    x = torch.randn((6, 3), dtype=torch.float64)
    t = torch.full((6,), 0.5, dtype=torch.float64)
    cond = Cond.repeat(1, (0.3, -0.2), True, 0.1, 6, dtype=torch.float64)
    assert classifier_free(m, 0.0) is m
    lam = 2.0
    expect = (1 + lam) * m(x, t, cond) - lam * m(x, t, cond.with_null(True))
    assert torch.allclose(classifier_free(m, lam)(x, t, cond), expect, atol=1e-12)
    # the null row ignores the condition; conditional rows do not
    other = Cond.repeat(0, (-0.9, 0.9), True, 0.9, 6, dtype=torch.float64)
    assert torch.allclose(m(x, t, cond.with_null(True)), m(x, t, other.with_null(True)))
    assert not torch.allclose(m(x, t, cond), m(x, t, other))
    with pytest.raises(ValueError):
        classifier_free(m, -1.0)


def test_guidance_variants_have_their_stated_norms():
    gen = torch.Generator().manual_seed(3)
    eps = torch.randn((8, 5), generator=gen, dtype=torch.float64)
    g = 100 * torch.randn((8, 5), generator=gen, dtype=torch.float64)
    w = torch.full((8, 1), 0.25, dtype=torch.float64)
    lam = 0.3
    added = {v: combine(v, eps, g, lam, w) - eps for v in ('linear', 'linear-unit',
                                                             'linear-norm')}
    assert torch.allclose(added['linear'], lam * 0.25 * g)
    assert torch.allclose(added['linear-unit'].norm(dim=1), torch.full((8,), lam,
                                                                        dtype=torch.float64))
    assert torch.allclose(added['linear-norm'].norm(dim=1), lam * eps.norm(dim=1))
    for v in added.values():  # every variant moves eps along +grad E (the score along -grad E)
        assert ((v * g).sum(1) > 0).all()
    cvx = combine('cvx', eps, g, lam, w)
    assert (cvx.norm(dim=1) <= eps.norm(dim=1) + 1e-12).all()
    assert torch.allclose(combine('cvx', eps, g, 1.0, w).norm(dim=1), eps.norm(dim=1))
    assert torch.allclose(combine('cvx', eps, g, 0.0, w), eps)
    assert torch.allclose(combine('linear-unit', eps, torch.zeros_like(g), lam, w), eps)
    with pytest.raises(ValueError, match='cvx'):
        combine('cvx', eps, g, 1.5, w)
    with pytest.raises(ValueError, match='unknown guidance'):
        combine('quadratic', eps, g, lam, w)


def test_energy_guidance_takes_the_gradient_at_the_one_step_prediction():
    m = _model()
    seen = []

    def grad_fn(x_hat):
        seen.append(x_hat.clone())
        return 2 * (x_hat - 1.0)  # E = |x - 1|^2

    guided = energy_guided(m, SDE, grad_fn, 'linear', scale=0.5, tau=2.0)
    x = torch.randn((4, 3), dtype=torch.float64)
    t = torch.full((4,), 0.3, dtype=torch.float64)
    cond = Cond.repeat(0, (0, 0), True, 0.0, 4, dtype=torch.float64)
    out = guided(x, t, cond)
    eps = m(x, t, cond)
    x_hat = predict_x0(SDE, x, t, eps)
    assert torch.allclose(seen[0], x_hat)
    w = (1 - SDE.alpha(t)).sqrt()[:, None] / 2.0
    assert torch.allclose(out, eps + 0.5 * w * 2 * (x_hat - 1.0))
    # guided sampling towards the minimum of E lowers E (an analytic energy)
    x1 = torch.randn((256, 3), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    cond = Cond.repeat(0, (0, 0), True, 0.0, 256, dtype=torch.float64)
    plain = ddim_sample(m, SDE, x1, cond, 20)
    pulled = ddim_sample(energy_guided(m, SDE, lambda xh: 2 * (xh - 1.0), 'linear-norm', 0.5),
                         SDE, x1, cond, 20)
    energy = lambda x: ((x - 1) ** 2).sum(1)  # noqa: E731
    assert energy(pulled).mean() < 0.5 * energy(plain).mean()


def test_particle_weights_are_the_softmax_and_a_seeded_run_repeats():
    e = np.array([-0.3, -0.1, 0.2, -0.3])
    w = ps_weights(e, 0.1)
    expect = np.exp(-e / 0.1) / np.exp(-e / 0.1).sum()
    assert np.allclose(w, expect, rtol=1e-12) and w.sum() == pytest.approx(1.0)
    assert np.isfinite(ps_weights(np.array([-1e6, 0.0]), 1e-3)).all()  # log-sum-exp
    rng = np.random.default_rng(0)
    base = np.arange(8.0).reshape(4, 2)
    assert np.array_equal(ps_resample(base, np.array([5.0, 5.0, -5.0, 5.0]), 3, 0.01, 0.0, rng),
                          base[[2, 2, 2]])
    # Algorithm 1 on an analytic case: decoding is the identity, E = |x - 2|^2
    def run(seed):
        return particle_sampling(lambda x: x.copy(), lambda x: ((x - 2) ** 2).sum(1), n=16,
                                 rounds=6, dim=2, tau=0.2, sigma=0.3,
                                 rng=np.random.default_rng(seed))
    a, b = run(7), run(7)
    assert np.array_equal(a.energies, b.energies) and len(a.energies) == 96
    # the control: fresh base points every round (no resampling), as many as the run's
    fresh = ((np.random.default_rng(7).standard_normal((96, 2)) - 2) ** 2).sum(1)
    # later rounds sit near the archive's good particles: their typical energy falls far below
    # both the first round's and fresh draws' (a minimum over more draws would not show this)
    last = a.energies[-16:].mean()
    assert last < 0.25 * a.energies[:16].mean() and last < 0.25 * fresh[-16:].mean()
    assert np.linalg.norm(a.base[-16:] - a.best()[0], axis=1).max() < 1.5  # concentrated
    assert a.best()[1] == a.energies.min()
    assert not np.array_equal(run(8).energies, a.energies)
    empty = Archive.empty(2)
    assert empty.base.shape == (0, 2)


def test_design_normalisation_round_trip_and_gradient_chain_rule():
    task = load_task('contain_shift')
    sc = DesignScaler.of(task)
    x = task.random_design(5, seed=0)
    u = sc.to_unit(x)
    assert (u >= -1).all() and (u <= 1).all()
    assert np.allclose(sc.from_unit(u), x)
    assert np.allclose(sc.from_unit(np.full((1, task.design_dim), 3.0)), task.upper)
    # E(x(u)) with E = c . x: dE/du = c * (hi - lo) / 2, by finite differences
    c = np.random.default_rng(1).normal(size=task.design_dim)
    du = 1e-6
    fd = np.array([(c @ sc.from_unit(u[0] + du * e, clip=False)
                    - c @ sc.from_unit(u[0] - du * e, clip=False)) / (2 * du)
                   for e in np.eye(task.design_dim)])
    assert np.allclose(sc.grad_to_unit(c[None])[0], fd, rtol=1e-6)
    f, has = goal_features(task.with_goal((0.35, 0.25)))
    assert has and np.allclose(f, [-1.0, 1.0])
    assert goal_features(load_task('ramp'))[1] is False


def test_a_short_training_run_samples_both_modes(two_mode_prior):
    task, prior = two_mode_prior
    u = prior.scaler.to_unit(prior.sample(task, 400, cfg_scale=0.0, steps=32, seed=0))
    mean = u.mean(1)
    near_plus, near_minus = np.abs(mean - 0.6) < 0.2, np.abs(mean + 0.6) < 0.2
    assert near_plus.mean() > 0.25 and near_minus.mean() > 0.25
    assert (near_plus | near_minus).mean() > 0.75  # few samples between the modes
    hist = prior.meta['history']
    assert hist[-1]['val_loss_ema'] < hist[0]['val_loss_ema']
    designs = prior.sample(task, 16, seed=3)
    task.validate_designs(designs)  # within the bounds
    assert np.array_equal(designs, prior.sample(task, 16, seed=3))


def test_prior_files_round_trip_and_bad_files_fail_cleanly(two_mode_prior, tmp_path):
    task, prior = two_mode_prior
    path = prior.save(tmp_path / 'p.pt')
    again = Prior.load(path)
    assert np.array_equal(again.sample(task, 8, seed=1), prior.sample(task, 8, seed=1))
    with pytest.raises(PriorError, match='no diffusion prior'):
        Prior.load(tmp_path / 'missing.pt')
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(PriorError, match='cannot read'):
        Prior.load(bad)
    torch.save({'format': 'something-else'}, tmp_path / 'foreign.pt')
    with pytest.raises(PriorError, match='not a diffdesign prior'):
        Prior.load(tmp_path / 'foreign.pt')
    state = prior.state()
    state['model_config'] = {**state['model_config'], 'hidden': 65}
    torch.save(state, tmp_path / 'mismatch.pt')
    with pytest.raises(PriorError, match='mismatched'):
        Prior.load(tmp_path / 'mismatch.pt')
    with pytest.raises(PriorError, match='not .contain_shift'):
        prior.cond(load_task('contain_shift'), 0.0, 2)
    with pytest.raises(PriorError, match='outside the range'):
        prior.cond(task.with_goal((0.62, 0.16)), 0.0, 2)  # trained at c ~ (0.5, 0.2) only
    with pytest.raises(ValueError, match='percentile'):
        prior.sample(task, 2, percentile=1.5)


def test_a_prior_knows_the_percentiles_of_its_data_and_refuses_others(two_mode_prior,
                                                                     tmp_path):
    import dataclasses

    from conftest import two_mode_dataset

    from diffdesign_ros.diffusion.finetune import FinetuneConfig, finetune_prior
    from diffdesign_ros.diffusion.train import PriorTrainConfig, train_prior

    task, prior = two_mode_prior
    data = two_mode_dataset(task)  # the fixture prior's training data
    # training recorded exactly its data's cost percentiles (not the (0, 1) of older files)
    assert prior.percentile_range == (data.percentiles.min(), data.percentiles.max())
    # a prior trained on the best 5 % of designs (a cost cutoff) serves only those
    keep = data.percentiles <= 0.05
    cut = dataclasses.replace(data, **{f: getattr(data, f)[keep] for f in (
        'designs', 'energies', 'percentiles', 'task_index', 'goals', 'run_index',
        'iteration')})
    cfg = PriorTrainConfig(steps=20, batch=32, hidden=16, layers=1, embed=8, val_goals=1,
                           val_every=20)
    narrow = train_prior(cut, cfg, tmp_path / 'cut', progress=False)
    lo, hi = cut.percentiles.min(), cut.percentiles.max()
    assert narrow.percentile_range == (lo, hi) and hi <= 0.05
    assert np.allclose(narrow.cond(task, hi, 2).percentile.numpy(), hi)
    edge = narrow.cond(task, hi + PERCENTILE_MARGIN, 1)  # within the margin: served as asked
    assert np.allclose(edge.percentile.numpy(), hi + PERCENTILE_MARGIN)
    with pytest.raises(PriorError, match=r'percentile 0.5 is outside .*\[0.*, 0.0.*\]'):
        narrow.cond(task, 0.5, 2)
    with pytest.raises(PriorError, match='outside'):
        narrow.sample(task, 2, percentile=hi + 2 * PERCENTILE_MARGIN)
    # fine-tuning widens the range to the union of the prior's and the new data's, never less
    ft = FinetuneConfig(steps=2, batch=16)
    assert finetune_prior(narrow, data, ft).percentile_range == prior.percentile_range
    assert finetune_prior(prior, cut, ft).percentile_range == prior.percentile_range
    # files from before the record was kept were trained on every design
    old = Prior.from_state({**prior.state(), 'meta': {}})
    assert old.percentile_range == (0.0, 1.0)


def test_one_step_decoder_shares_the_sampler_signature():
    m = _model(n_tasks=1)
    x1 = torch.randn((4, 3), dtype=torch.float64)
    cond = Cond.repeat(0, (0, 0), True, 0.0, 4, dtype=torch.float64)
    assert torch.allclose(one_step(m, SDE, x1, cond, 5), ddim_sample(m, SDE, x1, cond, 1))


def test_top_design_weights_give_their_share_of_each_batch():
    from diffdesign_ros.diffusion.train import draw_batch, top_weights

    pct = np.arange(1000) / 1000.0  # 11 examples at or below 0.01
    w = top_weights(pct, 0.01, 0.35)
    top = pct <= 0.01
    assert w[top].sum() / w.sum() == pytest.approx(0.35, abs=1e-12)
    assert torch.all(w[~torch.as_tensor(top)] == 1.0)
    idx = draw_batch(len(pct), 20000, torch.Generator().manual_seed(0), w)
    assert top[idx.numpy()].mean() == pytest.approx(0.35, abs=0.02)  # 6 standard errors
    # off: no weights, and the draws are the uniform ones of before
    assert top_weights(pct, 0.0, 0.0) is None
    assert torch.equal(draw_batch(1000, 64, torch.Generator().manual_seed(1), None),
                       torch.randint(1000, (64,), generator=torch.Generator().manual_seed(1)))
    for bad in ((0.01, 0.0), (0.0, 0.3), (0.01, 1.0), (-0.1, 0.3)):
        with pytest.raises(ValueError):
            top_weights(pct, *bad)
    with pytest.raises(ValueError, match='no design is at or below'):
        top_weights(pct + 0.5, 0.01, 0.35)
    with pytest.raises(ValueError, match='every design is at or below'):
        top_weights(np.zeros(10), 0.01, 0.35)
    # float32 percentiles (as training stores them): a design at exactly P is a top design
    p32 = np.array([0.1, 0.5, 0.9], np.float32)
    assert top_weights(p32, 0.1, 0.5)[0] == 2.0


def test_weights_outside_the_allowed_folders_get_one_refusal_and_open_nothing(tmp_path):
    """200 fuzzed paths: every one outside the roots gets the same message; nothing opened."""
    import os
    import sys

    from diffdesign_ros.diffusion.prior import OUTSIDE_ALLOWED, PriorError, allowed_weights

    root, other = tmp_path / 'allowed', tmp_path / 'secret'
    root.mkdir()
    other.mkdir()
    (root / 'p.pt').write_bytes(b'x')
    (other / 'key.pt').write_bytes(b'x')
    (root / 'out.pt').symlink_to(other / 'key.pt')         # a symlink out
    (root / 'in.pt').symlink_to(root / 'p.pt')             # a symlink that stays in
    (root / 'dir_out').symlink_to(other, target_is_directory=True)
    rng = np.random.default_rng(0)
    outside = [str(other / 'key.pt'), str(other / 'missing.pt'), '/etc/passwd', '/',
               str(root / '..' / 'secret' / 'key.pt'), str(root / 'out.pt'),
               str(root / 'dir_out' / 'key.pt'), str(root), '', 'x' * 5000,
               'a\x00b', str(root / 'p\x00.pt'), 'p\udcff.pt', '../../etc/shadow',
               str(tmp_path / 'allowed_sibling' / 'p.pt')]
    explicit = len(outside)
    for _ in range(185):  # random names in and around the folders
        base = [str(other), '/', '/etc', str(tmp_path), str(root / '..'), '..'][rng.integers(6)]
        name = ''.join(rng.choice(list('ab./\x00\udcff'), size=rng.integers(1, 12)))
        outside.append(os.path.join(base, name))
    inside = [str(root / 'p.pt'), str(root / 'in.pt'), str(root / 'missing.pt'),
              str(root / 'sub' / '..' / 'p.pt')]
    opened = []
    watching = [True]

    def audit(event, args):
        if watching[0] and event == 'open':
            opened.append(str(args[0]))
    sys.addaudithook(audit)
    try:
        answers = []
        for i, path in enumerate(outside):
            try:
                real = allowed_weights(path, [root])
            except PriorError as exc:
                answers.append(str(exc))
                continue
            assert i >= explicit, f'{path!r} is outside and was let through'
            assert os.path.commonpath([real, str(root.resolve())]) == str(root.resolve()), path
        kept = [allowed_weights(p, [root]) for p in inside]
    finally:
        watching[0] = False
    refused = len(answers)
    assert set(answers) == {OUTSIDE_ALLOWED} and refused >= 150, refused
    assert kept[0] == kept[1] == str((root / 'p.pt').resolve())
    assert opened == [], opened  # resolving a path opens no file
