"""The conditioning study: every (guidance scale, percentile) pair, summaries that pair goals.

A stub energy stands in for the ground truth; the prior is the shipped Contain one.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from diffdesign_ros.experiments import conditioning


class Bowl:
    """Energy: mean squared design value minus 1 (any smooth function would do)."""

    def energy(self, task, designs):
        """Return one energy per design."""
        return (designs ** 2).mean(1) - 1.0


def test_every_pair_runs_once_per_goal_and_resumes(tmp_path):
    kw = dict(variants=('contain',), n_goals=2, out=tmp_path, progress=False)
    done = conditioning.run(simulator=Bowl(), **kw)
    pairs = len(conditioning.CFG_SCALES) * len(conditioning.PERCENTILES)
    assert len(done['runs']) == 2 * pairs and not done['missing']
    assert all(len(r['energies']) == 16 and r['calls'] == [16] for r in done['runs'])
    rows = json.loads(done['paths']['json'].read_text())['summary']
    assert len(rows) == pairs and all(r['n'] == 2 for r in rows)
    # a row's numbers are its runs': the mean of each goal's batch mean, and of its minimum
    r0 = rows[0]
    sel = [r for r in done['runs'] if r['options']['cfg_scale'] == r0['cfg_scale']
           and r['options']['percentile'] == r0['percentile']]
    assert r0['mean_energy'][0] == pytest.approx(np.mean([np.mean(r['energies']) for r in sel]))
    assert r0['best_energy'][0] == pytest.approx(np.mean([np.min(r['energies']) for r in sel]))
    # nothing reruns: a simulator that must not be called
    again = conditioning.run(simulator=None, report_only=True, **kw)
    assert len(again['runs']) == 2 * pairs and not again['missing']
    assert done['paths']['png'].stat().st_size > 1000


def test_the_percentile_effect_pairs_goals():
    def run(p, gi, e):
        return {'variant': 'contain', 'goal_index': gi, 'energies': [e, e],
                'options': {'cfg_scale': 2.0, 'percentile': p}}

    runs = [run(0.0, 0, -0.5), run(1.0, 0, -0.3), run(0.0, 1, -0.2), run(1.0, 1, -0.1)]
    (eff,) = conditioning.percentile_effect(runs)
    assert eff['n'] == 2 and eff['difference'][0] == pytest.approx(-0.15)
    assert eff['difference'][1] == pytest.approx(np.std([-0.2, -0.1], ddof=1) / np.sqrt(2))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match='samples'):
        conditioning.study_config(samples=0)
