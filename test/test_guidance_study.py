"""The energy-guidance study: every (variant, scale, steps) against the unguided batch.

A stub energy with its gradient stands in for both simulators; the prior is the shipped
Contain one.
"""

from __future__ import annotations

import numpy as np
import pytest
from killable import Killable, Killed

from diffdesign_ros.experiments import guidance


class Bowl(Killable):
    """A bowl in design units with its gradient, that can be killed."""

    def energy(self, task, designs):
        """Return one energy per design."""
        self.count(len(designs))
        return ((designs - 0.2) ** 2).sum(1) - 1.0

    def energy_and_grad(self, task, designs):
        """Return the energies and their gradients."""
        return self.energy(task, designs), 2 * (designs - 0.2)


CFG = guidance.GuidanceConfig(variants=('linear-norm', 'cvx'), scales=(0.1, 2.0), steps=(2,),
                              batch=2, n_goals=2)


def test_each_setting_runs_once_per_goal_and_is_paired_with_the_unguided_batch(tmp_path):
    sim, truth = Bowl(), Bowl()  # the guiding simulator and, apart, the ground truth
    done = guidance.run(CFG, tmp_path, simulator=sim, ground_truth=truth, progress=False)
    # per goal: unguided (2 calls), linear-norm at 0.1 and 2, cvx at 0.1 (2 is outside [0, 1])
    assert len(done['runs']) == 2 * 4 and sim.calls == 2 * (2 + 3 * 2 * 3)
    guided = [r for r in done['runs'] if r['guidance'] != 'none']
    assert all(r['calls'] == 6 and r['gradient_calls'] == 4 for r in guided)
    rows = {(r['guidance'], r['scale']): r for r in done['summary']}
    ln = [r for r in done['runs'] if r['guidance'] == 'linear-norm' and r['scale'] == 0.1]
    base = {r['goal_index']: np.mean(r['final_gt']) for r in done['runs']
            if r['guidance'] == 'none'}
    want = np.mean([np.mean(r['final_gt']) - base[r['goal_index']] for r in ln])
    assert rows['linear-norm', 0.1]['vs_unguided'][0] == pytest.approx(want)
    # a pull down the bowl's gradient lowers the energy (no guidance: 0; the wrong sign: > 0).
    # The sign is the property: how much depends on where the shipped prior's samples start.
    assert want < 0
    # the scores are the ground truth's at each run's final designs: one call per design
    assert truth.calls == 2 * len(done['runs'])
    for r in done['runs']:
        final = np.asarray(r['final_designs'])
        assert final.shape == (2, 16)
        np.testing.assert_allclose(r['final_gt'], ((final - 0.2) ** 2).sum(1) - 1.0)
        # the same bowl, at the exact designs (the records keep them to 6 decimals)
        np.testing.assert_allclose(r['final_energies'], r['final_gt'], rtol=1e-5, atol=1e-5)
    assert done['paths']['png'].stat().st_size > 0


def test_learned_gradients_are_rescored_on_the_ground_truth(tmp_path):
    class Shifted(Bowl):
        def energy(self, task, designs):
            return super().energy(task, designs) + 5.0

    cfg = guidance.GuidanceConfig(**{**CFG.__dict__, 'backend': 'learned', 'n_goals': 1,
                                     'variants': ('linear-unit',), 'scales': (0.1,)})
    done = guidance.run(cfg, tmp_path, simulator=Shifted(), ground_truth=Bowl(),
                        progress=False)
    for r in done['runs']:
        assert np.allclose(np.asarray(r['final_energies']) - 5.0, r['final_gt'])


def test_a_killed_sweep_resumes_and_bad_settings_are_refused(tmp_path):
    with pytest.raises(Killed):
        guidance.run(CFG, tmp_path, simulator=Bowl(kill_after=2 + 6 + 3), progress=False)
    assert len(list((tmp_path / 'runs').glob('*.json'))) == 2
    resumed = Bowl()
    done = guidance.run(CFG, tmp_path, simulator=resumed, progress=False)
    assert resumed.calls == 2 * (2 + 3 * 6) - (2 + 6) and len(done['runs']) == 8
    whole = guidance.run(CFG, tmp_path / 'whole', simulator=Bowl(), progress=False)
    assert done['summary'] == whole['summary']
    for bad in ({'variants': ('quadratic',)}, {'scales': (0.0,)}, {'steps': ()},
                {'backend': 'gns'}, {'batch': 0}):
        with pytest.raises(ValueError):
            guidance.GuidanceConfig(**bad).validate()


def test_a_setting_whose_gradients_fail_is_recorded_as_failed(tmp_path):
    class Rough(Bowl):
        """Non-finite gradients far from the bowl (as a learned model can give)."""

        def energy_and_grad(self, task, designs):
            e, g = super().energy_and_grad(task, designs)
            return e, np.where(np.abs(designs - 0.2).max(1, keepdims=True) > 0.5, np.nan, g)

    cfg = CFG
    done = guidance.run(cfg, tmp_path, simulator=Rough(), progress=False)
    failed = [r for r in done['runs'] if 'failed' in r]
    assert failed and all('non-finite gradients' in r['failed'] for r in failed)
    assert all(r['final_gt'] == [] and r['final_designs'] == [] for r in failed)
    rows = {(r['guidance'], r['scale']): r for r in done['summary']}
    assert sum(r['failed'] for r in rows.values()) == len(failed)
    assert any(r['n'] == 2 and r['failed'] == 0 for r in rows.values())  # the others scored
    again = Rough()
    assert guidance.run(cfg, tmp_path, simulator=again, progress=False)['summary'] == \
        done['summary'] and again.calls == 0  # failed runs are records too: nothing reruns
    assert '| failed |' in done['paths']['md'].read_text()


def test_records_made_with_another_prior_are_refused(tmp_path, monkeypatch):
    from diffdesign_ros.diffusion import prior

    cfg = guidance.GuidanceConfig(**{**CFG.__dict__, 'n_goals': 1, 'variants': ('cvx',),
                                     'scales': (0.1,)})
    done = guidance.run(cfg, tmp_path, simulator=Bowl(), progress=False)
    assert {r['prior'] for r in done['runs']} == {
        guidance.file_hash(prior.resolve_weights('', 'contain'))}
    other = tmp_path / 'other_prior.pt'
    other.write_bytes(b'not the shipped prior')
    monkeypatch.setattr(prior, 'resolve_weights', lambda weights, task: str(other))
    with pytest.raises(ValueError, match='differ: prior'):
        guidance.run(cfg, tmp_path, report_only=True, progress=False)
