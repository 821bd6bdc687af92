"""The data-quality study: one prior per (data, cutoff), scored per held-out goal, resumable.

A small recorded campaign (random search on Contain and Ramp, a stub energy) stands in for the
ground-truth campaign; the priors train for a few steps only: the test checks what each prior
was trained on and how the study is kept, not how good the priors are.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from killable import Killable, Killed

from diffdesign_ros.diffusion.prior import Prior
from diffdesign_ros.experiments import data_quality as dq
from diffdesign_ros.experiments.campaign import CampaignConfig, run_campaign


class Stub(Killable):
    """A smooth energy that can be killed."""

    def energy(self, task, designs):
        """Return one energy per design."""
        self.count(len(designs))
        return ((designs - 0.1) ** 2).sum(1) - 1.0


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    out = tmp_path_factory.mktemp('bags')
    cfg = CampaignConfig(tasks=('contain', 'ramp'), methods=('random',), goals_per_task=3,
                         seeds_per_goal=2, budget=32, options={'random': {'batch': 16}})
    run_campaign(cfg, out, progress=False, simulator=Stub())
    return out


CFG = dq.QualityConfig(cutoffs=(1.0, 0.25), samples=4, n_goals=2, train_steps=20)


def test_each_prior_is_trained_on_its_data_and_scored_on_the_target(bags, tmp_path):
    sim = Stub()
    done = dq.run(CFG, bags, tmp_path, simulator=sim, progress=False)
    assert len(done['runs']) == 6 * 2 and not done['missing'] and sim.calls == 6 * 2 * 4
    priors = {p.stem: Prior.load(p) for p in (tmp_path / 'priors').glob('*.pt')}
    assert set(priors) == {'matching-p1', 'matching-p0.25', 'non-matching-p1',
                           'non-matching-p0.25', 'both-p1', 'both-p0.25'}
    counts = {k: p.meta['examples_by_task'] for k, p in priors.items()}
    # 3 goals x 2 seeds x 32 designs of Contain; 2 seeds x 32 of Ramp (no goal c)
    assert counts['matching-p1'] == {'contain': 192}
    assert counts['non-matching-p1'] == {'ramp': 64}
    assert counts['both-p1'] == {'contain': 192, 'ramp': 64}
    assert 0 < counts['both-p0.25']['contain'] < 0.3 * 192
    assert priors['non-matching-p1'].task_names == ['ramp']
    by = {r['label']: r for r in done['runs'] if r['goal_index'] == 0}
    assert by['non-matching-p1']['sampled_as'] == 'ramp'
    assert by['both-p1']['sampled_as'] == by['matching-p1']['sampled_as'] == 'contain'
    rows = json.loads(done['paths']['json'].read_text())['summary']
    mine = next(r for r in rows if r['label'] == 'both-p0.25')
    sel = [r for r in done['runs'] if r['label'] == 'both-p0.25']
    assert mine['best'][0] == pytest.approx(np.mean([r['best'] for r in sel]))
    ref = next(r for r in rows if r['label'] == 'matching-p1')
    assert ref['vs_matching_all'][0] == 0.0
    assert done['paths']['png'].stat().st_size > 0


def test_a_killed_study_resumes_and_reuses_its_priors(bags, tmp_path):
    with pytest.raises(Killed):
        dq.run(CFG, bags, tmp_path, simulator=Stub(kill_after=4 * 5), progress=False)
    kept = sorted(p.name for p in (tmp_path / 'runs').glob('*.json'))
    assert len(kept) == 5  # five goals scored, the sixth in progress when killed
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / 'priors').glob('*.pt')}
    resumed = Stub()
    done = dq.run(CFG, bags, tmp_path, simulator=resumed, progress=False)
    assert resumed.calls == 4 * (12 - 5) and len(done['runs']) == 12
    for name, stamp in stamps.items():  # trained once, reused
        assert (tmp_path / 'priors' / name).stat().st_mtime_ns == stamp
    whole = dq.run(CFG, bags, tmp_path / 'whole', simulator=Stub(), progress=False)
    strip = [{k: v for k, v in r.items() if k != 'seconds'} for r in done['runs']]
    assert strip == [{k: v for k, v in r.items() if k != 'seconds'} for r in whole['runs']]
    report = dq.run(CFG, bags, tmp_path, simulator=None, progress=False, report_only=True)
    assert len(report['runs']) == 12 and not report['missing']


def test_bad_settings_and_missing_data_are_refused(bags, tmp_path):
    for bad in ({'data': ('other',)}, {'cutoffs': (0.0,)}, {'samples': 0},
                {'other': 'contain'}):
        with pytest.raises(ValueError):
            dq.QualityConfig(**bad).validate()
    with pytest.raises(ValueError, match='needs the runs of contain and obstacle'):
        dq.run(dq.QualityConfig(other='obstacle'), bags, tmp_path, simulator=Stub(),
               progress=False)
    dq.run(CFG, bags, tmp_path, simulator=Stub(), progress=False)
    longer = dq.QualityConfig(**{**CFG.__dict__, 'train_steps': 30})
    with pytest.raises(ValueError, match='measured with other settings'):  # the records
        dq.run(longer, bags, tmp_path, simulator=Stub(), progress=False)
    for record in (tmp_path / 'runs').glob('*.json'):
        record.unlink()
    with pytest.raises(ValueError, match='trained under other settings'):  # the priors
        dq.run(longer, bags, tmp_path, simulator=Stub(), progress=False)
