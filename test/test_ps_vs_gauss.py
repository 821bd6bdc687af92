"""The particle-sampling study on Bi-modal: curves at equal sample counts, sides, resuming.

A small prior trained on two clusters of Bi-modal designs and a stub energy stand in for the
shipped prior and the ground truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from killable import Killable, Killed

from diffdesign_ros.experiments import ps_vs_gauss as pvg
from diffdesign_ros.experiments.efficiency import best_at
from diffdesign_ros.physics.tasks import load_task


class Stub(Killable):
    """A bowl around a design of the positive cluster, that can be killed."""

    def energy(self, task, designs):
        """Return one energy per design."""
        self.count(len(designs))
        u = 2 * (designs - task.lower) / (task.upper - task.lower) - 1
        return ((u - 0.6) ** 2).mean(1) - 1.0


@pytest.fixture(scope='module')
def prior_file(tmp_path_factory):
    import torch

    from diffdesign_ros.bags.dataset import Dataset
    from diffdesign_ros.diffusion.normalize import DesignScaler
    from diffdesign_ros.diffusion.train import PriorTrainConfig, train_prior

    task = load_task('bimodal')
    rng = np.random.default_rng(0)
    n = 400
    sign = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    u = sign[:, None] * 0.6 + 0.05 * rng.standard_normal((n, task.design_dim))
    ds = Dataset(designs=DesignScaler.of(task).from_unit(u), energies=-np.abs(sign),
                 percentiles=rng.random(n), task_index=np.zeros(n, np.int64),
                 goals=np.full((n, 2), np.nan), run_index=np.zeros(n, np.int64),
                 iteration=np.zeros(n, np.int64), task_names=['bimodal'],
                 runs=[{'bag': 'x', 'run_id': 'x', 'method': 'cem'}])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = PriorTrainConfig(steps=300, batch=128, lr=3e-3, hidden=48, layers=2, embed=16,
                           ema=0.98, val_goals=0, val_every=100)
    prior = train_prior(ds, cfg, tmp_path_factory.mktemp('run'), progress=False)
    torch.set_num_threads(threads)
    return str(prior.save(tmp_path_factory.mktemp('prior') / 'prior_bimodal.pt'))


def test_the_tip_of_the_flat_tool_and_the_midline():
    task = load_task('bimodal')
    flat = np.zeros((1, task.design_dim))
    assert pvg.tip_x('bimodal', flat)[0] == pytest.approx(0.3 + 0.4)  # anchor x + length
    shifted = flat.copy()
    shifted[0, -2] = -0.1
    assert pvg.tip_x('bimodal', shifted)[0] == pytest.approx(0.6)
    assert pvg.midline('bimodal') == pytest.approx(0.5)
    with pytest.raises(ValueError, match='one reward region'):
        pvg.midline('contain')


def test_curves_at_equal_counts_pairs_and_sides(prior_file, tmp_path):
    done = pvg.run(tmp_path, n_runs=2, budget=32, weights=prior_file, simulator=Stub(),
                   progress=False)
    runs, s = done['runs'], done['summary']
    assert len(runs) == 6 and all(len(r['designs']) == 32 == len(r['energies']) for r in runs)
    assert set(s['curves']) == {'gauss', 'ps', 'random'}
    assert s['curves']['ps']['counts'] == [16, 32]
    ps = {r['goal_index']: r for r in runs if r['label'] == 'ps'}
    ga = {r['goal_index']: r for r in runs if r['label'] == 'gauss'}
    want = np.mean([best_at(ps[g], 32) - best_at(ga[g], 32) for g in (0, 1)])
    assert s['paired']['ps-gauss']['mean'][1] == pytest.approx(want)
    # the first round of PS is the Gaussian batch of the same seed
    assert all(ps[g]['energies'][:16] == ga[g]['energies'][:16] for g in (0, 1))
    level = np.quantile(np.concatenate([r['energies'] for r in runs]), pvg.GOOD)
    assert s['good_level'] == pytest.approx(level)
    for label, side in s['sides'].items():
        good = [np.asarray(r['designs'])[np.asarray(r['energies']) <= level]
                for r in runs if r['label'] == label]
        assert side['good_designs'] == sum(len(g) for g in good)
        both = sum(int(len(g) > 0 and (pvg.tip_x('bimodal', g) < 0.5).any()
                       and (pvg.tip_x('bimodal', g) >= 0.5).any()) for g in good)
        assert side['both_sides'] == both
        tips = [pvg.tip_x('bimodal', g) for g in good if len(g)]
        if tips:
            assert side['left_share'] == pytest.approx(np.mean(np.concatenate(tips) < 0.5))
        else:
            assert side['left_share'] is None
    assert json.loads(done['paths']['json'].read_text())['curves']['gauss']['n'] == 2
    assert done['paths']['png'].stat().st_size > 0
    assert 'ps-gauss' in done['paths']['md'].read_text()


def test_a_killed_study_resumes_and_loses_only_the_run_in_progress(prior_file, tmp_path):
    with pytest.raises(Killed):
        pvg.run(tmp_path, n_runs=2, budget=32, weights=prior_file, simulator=Stub(100),
                progress=False)
    kept = len(list((tmp_path / 'runs').glob('*.json')))
    assert kept == 3  # 100 calls: three runs of 32 finished, the fourth in progress
    resumed = Stub()
    done = pvg.run(tmp_path, n_runs=2, budget=32, weights=prior_file, simulator=resumed,
                   progress=False)
    assert resumed.calls == 32 * (6 - kept) and len(done['runs']) == 6
    whole = pvg.run(tmp_path / 'whole', n_runs=2, budget=32, weights=prior_file,
                    simulator=Stub(), progress=False)
    assert done['summary'] == whole['summary']
