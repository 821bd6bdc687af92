"""The closed-loop study: rounds of diffusion runs, each retraining the prior on their bags.

A stub energy stands in for the ground truth (the loop's logic needs no MPM); the priors are
tiny. The study itself, on the ground truth, is ``diffdesign study retrain-loop``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from diffdesign_ros.bags import read_run
from diffdesign_ros.diffusion.prior import Prior
from diffdesign_ros.diffusion.versions import latest_version, version_path
from diffdesign_ros.experiments.retrain_loop import (
    LoopConfig,
    report,
    run_loop,
    save,
    summarise,
)


class Bowl:
    """A quadratic bowl per goal c; optionally raises on the n-th call (a kill)."""

    def __init__(self, fail_on_call: int | None = None) -> None:
        """Count calls; fail on ``fail_on_call``."""
        self.calls, self.fail_on_call = 0, fail_on_call

    def energy(self, task, designs):
        """Return the distance of each design from a goal-dependent centre, minus 1."""
        self.calls += 1
        if self.calls == self.fail_on_call:
            raise RuntimeError('killed')
        centre = 0.3 * np.sin(np.arange(designs.shape[1]) + 10 * task.goal[0])
        return ((designs - centre) ** 2).sum(1) / designs.shape[1] - 1.0


CFG = LoopConfig(rounds=3, goals=2, budget=16, method='diffusion',
                 options={'batch': 8, 'steps': 4}, campaign_goals=2, base_steps=20,
                 finetune_steps=5)


def test_each_round_runs_on_the_last_version_and_retrains_on_every_bag_so_far(tmp_path):
    record = run_loop(CFG, tmp_path, simulator=Bowl(), progress=False)
    assert [rd['prior_version'] for rd in record['rounds']] == [1, 2, 3]
    assert latest_version(tmp_path / 'weights', 'contain').version == 3
    # version k+1 is version k fine-tuned on the campaign and rounds 1..k
    campaign = 2 * 2 * 64  # goals x methods x calls
    for k, rd in enumerate(record['rounds'][:-1], start=1):
        meta = Prior.load(version_path(tmp_path / 'weights', 'contain', k + 1)).meta
        assert meta['finetune'][-1]['examples'] == campaign + k * CFG.goals * CFG.budget
        assert len(rd['runs']) == CFG.goals
    # every run of a round used that round's version and is in its bag
    for rd in record['rounds']:
        bags = sorted((tmp_path / f'round_{rd["round"]}' / 'bags').iterdir())
        assert len(bags) == CFG.goals
        want = str(version_path(tmp_path / 'weights', 'contain', rd['prior_version']))
        for bag, run in zip(bags, rd['runs'], strict=True):
            log = read_run(bag)
            assert json.loads(log.options_json)['weights'] == want
            assert log.energies().min() == run['best'][-1]
    rows = summarise(record)
    assert [r['round'] for r in rows] == [1, 2, 3] and all(r['goals'] == 2 for r in rows)
    paths = save(record, tmp_path)
    assert paths['png'].stat().st_size > 1000 and '| 3 | 3 |' in paths['md'].read_text()
    # the report rebuilds the same record from the run records alone
    md = paths['md'].read_text()
    assert report(tmp_path) == json.loads(json.dumps(record))
    save(report(tmp_path), tmp_path)
    assert paths['md'].read_text() == md


def test_a_killed_loop_resumes_and_loses_only_the_run_in_progress(tmp_path):
    full = run_loop(CFG, tmp_path / 'full', simulator=Bowl(), progress=False)
    # energy calls (batches): the campaign 4 runs x 4, the reference 2 x 1, round 1 2 x 2;
    # die in the first batch of round 2
    with pytest.raises(RuntimeError, match='killed'):
        run_loop(CFG, tmp_path / 'cut', simulator=Bowl(fail_on_call=16 + 2 + 4 + 1),
                 progress=False)
    assert latest_version(tmp_path / 'cut' / 'weights', 'contain').version == 2
    first = (tmp_path / 'cut' / 'round_1' / 'runs' / 'c0.json').read_text()
    bowl = Bowl()
    again = run_loop(CFG, tmp_path / 'cut', simulator=bowl, progress=False)
    assert (tmp_path / 'cut' / 'round_1' / 'runs' / 'c0.json').read_text() == first
    assert bowl.calls == 2 * 2 + 2 * 2  # rounds 2 and 3 only: nothing finished ran again
    assert len(list((tmp_path / 'cut' / 'round_2' / 'bags').iterdir())) == CFG.goals
    for a, b in zip(full['rounds'], again['rounds'], strict=True):
        assert [r['best'] for r in a['runs']] == [r['best'] for r in b['runs']]


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match='diffusion or diffusion_ps'):
        LoopConfig(method='cem').validate()
    with pytest.raises(ValueError, match='weights'):
        LoopConfig(options={'weights': 'x.pt'}).validate()
