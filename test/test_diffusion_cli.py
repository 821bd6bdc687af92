"""``diffdesign train prior``, ``diffdesign sample`` and ``diffdesign study``: files and errors."""

import json

import numpy as np
import pytest
from conftest import two_mode_dataset

from diffdesign_ros.cli import main
from diffdesign_ros.diffusion.prior import Prior
from diffdesign_ros.physics.tasks import load_task


def test_train_prior_writes_a_loadable_prior_and_resumes(tmp_path, capsys):
    task = load_task('contain')
    data = two_mode_dataset(task, n=200).save(tmp_path / 'd.npz')
    args = ['train', 'prior', '--data', str(data), '--out', str(tmp_path / 'p.pt'),
            '--run-dir', str(tmp_path / 'run'), '--steps', '40', '--batch', '32', '--hidden',
            '16', '--layers', '1', '--embed', '8', '--val-goals', '1', '--val-every', '20',
            '--quiet']
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out['tasks'] == ['contain'] and out['val_examples'] > 0 and 'val_loss_ema' in out
    prior = Prior.load(tmp_path / 'p.pt')
    assert prior.meta['history'][-1]['step'] == 40
    # resuming a finished run trains nothing and writes the same weights
    assert main(args[:-1] + ['--resume', '--quiet', '--out', str(tmp_path / 'q.pt')]) == 0
    again = Prior.load(tmp_path / 'q.pt')
    assert np.array_equal(again.sample(task, 4, seed=0), prior.sample(task, 4, seed=0))
    # other settings on --resume are refused
    changed = [a if a != '40' else '60' for a in args] + ['--resume']
    assert main(changed) == 2
    assert 'other settings' in capsys.readouterr().err


def test_sample_writes_valid_designs_and_bad_input_exits_2(two_mode_prior_file, tmp_path,
                                                           capsys):
    out = tmp_path / 's.npy'
    assert main(['sample', '--task', 'contain', '--n', '5', '--weights',
                 str(two_mode_prior_file), '--out', str(out), '--steps', '8']) == 0
    designs = np.load(out)
    capsys.readouterr()
    assert designs.shape == (5, 16)
    load_task('contain').validate_designs(designs)
    assert main(['sample', '--task', 'contain', '--n', '3', '--weights',
                 str(two_mode_prior_file), '--steps', '8']) == 0
    text = capsys.readouterr().out.strip().splitlines()
    assert len(text) == 3 and len(text[-1].split()) == 16
    for bad, words in ((['--n', '0'], 'n must be'), (['--percentile', '3'], 'percentile'),
                       (['--task', 'contain_shift'], 'trained on'),
                       (['--weights', str(tmp_path / 'none.pt')], 'no diffusion prior')):
        argv = ['sample', '--task', 'contain', '--weights', str(two_mode_prior_file)] + bad
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1


def test_study_report_of_an_empty_folder_and_bad_items(tmp_path, capsys):
    assert main(['study', 'efficiency', '--methods', 'random', '--goals', '1', '--variants',
                 'contain', '--out', str(tmp_path), '--report', '--quiet']) == 0
    assert 'not finished yet' in capsys.readouterr().out
    assert main(['study', 'efficiency', '--methods', 'random', '--budget', 'cem=5', '--out',
                 str(tmp_path), '--report']) == 2


class _CountingSim:
    """An analytic ground truth stand-in that counts its calls."""

    def __init__(self):
        self.calls = 0

    def energy(self, task, designs):
        self.calls += len(designs)
        return -np.exp(-((designs - task.upper * 0.5) ** 2).sum(1))


def test_study_records_resume_and_refuse_other_settings(tmp_path):
    from diffdesign_ros.experiments import efficiency as ef

    cfg = ef.study_config(['random'], ['random=40'], None, ['contain'], 1)
    sim = _CountingSim()
    first = ef.run_study(cfg, tmp_path, simulator=sim, progress=False)
    assert sim.calls == 40 and first['runs'][0]['calls'] == [16, 32, 40]
    again = ef.run_study(cfg, tmp_path, simulator=sim, progress=False)
    assert sim.calls == 40 and again['runs'] == first['runs']  # reused, nothing rerun
    other = ef.StudyConfig(**{**cfg.__dict__, 'budgets': {'random': 48}})
    with pytest.raises(ValueError, match='other settings'):
        ef.run_study(other, tmp_path, simulator=sim, progress=False)
    paths = ef.save(first['runs'], tmp_path / 'report')
    assert paths['png'].stat().st_size > 0 and 'random' in paths['md'].read_text()
    # another goal seed: goals of their own, not the evaluation goals
    own = ef.study_config(['random'], ['random=40'], None, ['contain'], 1, seed=777)
    drawn = ef.run_study(own, tmp_path / 'own', simulator=sim, progress=False)['runs']
    assert drawn[0]['goal'] == list(ef.heldout_goals('contain', 1, 777)[0])
    assert drawn[0]['goal'] != first['runs'][0]['goal']


class _GradSim(_CountingSim):
    """The analytic stand-in with its gradient (so Adam can run in the study)."""

    def energy_and_grad(self, task, designs):
        e = self.energy(task, designs)
        return e, -2 * (designs - task.upper * 0.5) * e[:, None]


def test_study_runs_tasks_without_a_goal_as_seeds_with_per_task_budgets_and_adam(tmp_path):
    from diffdesign_ros.experiments import efficiency as ef

    cfg = ef.study_config(['random', 'adam'], ['random=32', 'ramp/random=48', 'adam=16'],
                          None, ['contain', 'ramp'], 2)
    assert cfg.budget_of('contain', 'random') == 32 and cfg.budget_of('ramp', 'random') == 48
    sim = _GradSim()
    runs = ef.run_study(cfg, tmp_path, simulator=sim, progress=False)['runs']
    by = {(r['variant'], r['label'], r['goal_index']): r for r in runs}
    assert len(by) == 8 and sim.calls == 2 * (32 + 48 + 16 + 16)
    assert by['ramp', 'random', 0]['goal'] is None and by['ramp', 'random', 0]['calls'][-1] == 48
    assert by['contain', 'random', 0]['goal'] is not None
    # the two runs of a task without c differ by their seeds; Adam descends on the gradient
    assert by['ramp', 'random', 0]['best_design'] != by['ramp', 'random', 1]['best_design']
    assert by['ramp', 'adam', 0]['best'][-1] < by['ramp', 'adam', 0]['best'][0]
    again = ef.run_study(cfg, tmp_path, simulator=sim, progress=False)['runs']
    assert sim.calls == 2 * (32 + 48 + 16 + 16) and again == runs  # records reused
    for bad in (['ramp/cem=5'], ['obstacle/random=5'], ['random=x']):
        with pytest.raises(ValueError, match='--budget'):
            ef.study_config(['random'], bad, None, ['contain', 'ramp'], 1)
    # a budget of 0 on a task leaves the label out there (e.g. a long run on one task only)
    one = ef.study_config(['random', 'long=random'], ['random=16', 'long=0', 'ramp/long=24'],
                          None, ['contain', 'ramp'], 1)
    done = ef.run_study(one, tmp_path / 'one', simulator=_GradSim(), progress=False)
    assert sorted((r['variant'], r['label']) for r in done['runs']) == [
        ('contain', 'random'), ('ramp', 'long'), ('ramp', 'random')] and not done['missing']
    with pytest.raises(ValueError, match='no budget'):
        ef.study_config(['random'], ['random=0'], None, ['contain', 'ramp'], 1)
    paths = ef.save(runs, tmp_path / 'report')
    assert 'ramp' in paths['md'].read_text() and paths['png'].stat().st_size > 0
    gain = ef.gains(runs)['ramp/adam']
    assert gain == [r['best'][0] - r['best'][-1] for r in runs if r['variant'] == 'ramp'
                    and r['label'] == 'adam'] and min(gain) > 0  # 16 calls: all within 64
    random = ef.gains(runs, at=32)['ramp/random']
    assert random == [r['best'][0] - ef.best_at(r, 32) for r in runs if r['variant'] == 'ramp'
                      and r['label'] == 'random']
    assert f'| ramp | adam | 2 | {np.mean(gain):.3f}' in paths['md'].read_text()
