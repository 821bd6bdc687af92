"""Every study killed halfway resumes and loses at most the run in progress.

The kill is a simulator that raises after a given number of calls, inside a run; the second
invocation gets a fresh simulator that counts its calls. It must spend exactly the calls of
the runs that had not finished (the run in progress included), and its results must equal an
uninterrupted study's in another folder. A stub energy stands in for the ground truth; the
diffusion runs sample the shipped Contain prior.
"""

from __future__ import annotations

import numpy as np
import pytest
from killable import Killable, Killed

from diffdesign_ros.experiments import conditioning
from diffdesign_ros.experiments import efficiency as ef


class Bowl(Killable):
    """A smooth energy with its gradient, that can be killed."""

    def energy(self, task, designs):
        """Return one energy per design ``[B]``."""
        self.count(len(designs))
        u = (designs - task.lower) / (task.upper - task.lower)
        return ((u - 0.7) ** 2).mean(1) - 1.0

    def energy_and_grad(self, task, designs):
        """Return the energies ``[B]`` and their gradients ``[B, D]``."""
        e = self.energy(task, designs)
        u = (designs - task.lower) / (task.upper - task.lower)
        return e, 2 * (u - 0.7) / designs.shape[1] / (task.upper - task.lower)


def _strip(runs):
    """Return the runs without their wall time (the one field a rerun may change)."""
    return [{k: v for k, v in r.items() if k != 'seconds'} for r in runs]


def _kill_and_resume(run, total_calls: int, kill_after: int, tmp_path):
    """Run ``run(out, sim)`` killed after ``kill_after`` calls, then again; check both."""
    with pytest.raises(Killed):
        run(tmp_path / 'killed', Bowl(kill_after))
    records = sorted((tmp_path / 'killed' / 'runs').glob('*.json'))
    assert records, 'nothing was kept before the kill'
    kept = {p.name for p in records}
    resumed = Bowl()
    second = run(tmp_path / 'killed', resumed)
    whole = Bowl()
    reference = run(tmp_path / 'whole', whole)
    assert whole.calls == total_calls
    finished_calls = sum(r['calls'][-1] for r in second['runs'] if f'{r["run_id"]}.json' in kept)
    # the runs finished before the kill are not run again; the one in progress is
    assert resumed.calls == total_calls - finished_calls
    assert 0 < finished_calls <= kill_after
    assert _strip(second['runs']) == _strip(reference['runs'])
    return second


def _with_ids(result):
    for r in result['runs']:
        r['run_id'] = ef.run_id_of(r['variant'], r['label'], r['goal_index'])
    return result


def test_cost_vs_calls_resumes_after_a_kill(tmp_path):
    opts = '{"diffusion_ps": {"steps": 4, "particles": 8}}'
    # the diffusion method needs a prior of its task: only Contain's ships with the tests
    contain = ef.study_config(['random', 'cem', 'adam', 'diffusion_ps'],
                              ['random=48', 'cem=32', 'adam=16', 'diffusion_ps=32'], opts,
                              ['contain'], 2)
    ramp = ef.study_config(['random', 'cem', 'adam'], ['random=48', 'ramp/cem=16', 'adam=16'],
                           None, ['ramp'], 2)

    def run(out, sim):
        a = _with_ids(ef.run_study(contain, out, simulator=sim, progress=False))
        b = _with_ids(ef.run_study(ramp, out, simulator=sim, progress=False))
        return {'runs': a['runs'] + b['runs']}

    total = 2 * (48 + 32 + 16 + 32) + 2 * (48 + 16 + 16)
    # killed inside Contain's second goal (its first took 128 calls), then inside Ramp's runs
    for kill_after in (150, 2 * 128 + 60):
        _kill_and_resume(run, total, kill_after, tmp_path / f'k{kill_after}')


def test_conditioning_resumes_after_a_kill(tmp_path):
    def run(out, sim):
        return _with_ids(conditioning.run(('contain',), 2, out, simulator=sim, progress=False))

    pairs = len(conditioning.CFG_SCALES) * len(conditioning.PERCENTILES)
    done = _kill_and_resume(run, 2 * pairs * 16, 16 * pairs + 40, tmp_path)
    assert np.isfinite([np.mean(r['energies']) for r in done['runs']]).all()


def test_a_report_without_the_prior_file_uses_its_records_and_names_them(tmp_path):
    import shutil

    from diffdesign_ros.diffusion.prior import default_weights

    weights = tmp_path / 'variant.pt'
    shutil.copy(default_weights('contain'), weights)
    opts = f'{{"variant": {{"weights": "{weights}", "steps": 4, "particles": 8}}}}'
    cfg = ef.study_config(['random', 'variant=diffusion_ps'], ['random=16', 'variant=16'],
                          opts, ['contain'], 1)
    done = ef.run_study(cfg, tmp_path / 'study', simulator=Bowl(), progress=False)
    assert not done['unverified'] and len(done['runs']) == 2
    weights.unlink()  # the variant's weights are not kept, its records are
    with pytest.raises(ValueError):  # a run cannot be made without them
        ef.run_study(cfg, tmp_path / 'study', simulator=Bowl(), progress=False)
    report = ef.run_study(cfg, tmp_path / 'study', progress=False, report_only=True)
    assert report['runs'] == done['runs'] and not report['missing']
    assert report['unverified'] == [ef.run_id_of('contain', 'variant', 0)]
    # any other setting still has to match the record
    other = ef.study_config(['variant=diffusion_ps'], ['variant=32'], opts, ['contain'], 1)
    with pytest.raises(ValueError, match='other settings'):
        ef.run_study(other, tmp_path / 'study', progress=False, report_only=True)
    # a run never made stays missing
    more = ef.study_config(['variant=diffusion_ps'], ['variant=16'], opts, ['contain'], 2)
    assert ef.run_study(more, tmp_path / 'study', progress=False,
                        report_only=True)['missing'] == [ef.run_id_of('contain', 'variant', 1)]


def test_a_study_call_keeps_the_reports_other_labels_and_replaces_its_own(tmp_path):
    import json

    out = tmp_path / 'study'
    both = ef.study_config(['random', 'cem'], ['random=16', 'cem=16'], None, ['ramp'], 2)
    ef.save(ef.run_study(both, out, simulator=Bowl(), progress=False)['runs'], out)
    reported = ef.reported_runs(out)
    assert sorted(reported) == [('ramp', m, g) for m in ('cem', 'random') for g in (0, 1)]
    # CEM again on one goal: its row is this call's runs, random search's stay from the report
    cem = ef.study_config(['cem'], ['cem=16'], None, ['ramp'], 1)
    runs = ef.run_study(cem, out, simulator=Bowl(), progress=False)['runs']
    merged = ef.with_reported(cem, runs, out, reported)
    assert [(r['label'], r['goal_index']) for r in merged] == [
        ('cem', 0), ('random', 0), ('random', 1)]
    kept = json.loads((out / 'runs' / 'ramp-random-c01.json').read_text())
    assert merged[2]['best'] == kept['run']['best'] and merged[2]['budget'] == 16
    (out / 'runs' / 'ramp-random-c01.json').unlink()  # a removed record leaves the report
    assert [r['goal_index'] for r in ef.with_reported(cem, [], out, reported)] == [0]
    for bad in ({'runs': [{'variant': 'ramp', 'label': 'cem'}]},  # an older report
                {'runs': [{'variant': 'ramp', 'label': 'cem', 'goal_index': True}]}, [3]):
        (out / 'efficiency.json').write_text(json.dumps(bad))
        with pytest.raises(ValueError, match='not a study report'):
            ef.reported_runs(out)


def test_a_study_refuses_labels_that_ran_other_goals_under_one_goal_index(tmp_path):
    out = tmp_path / 'study'
    held = ef.study_config(['random'], ['random=16'], None, ['contain'], 2)
    first = ef.run_study(held, out, simulator=Bowl(), progress=False)['runs']
    ef.save(first, out)
    before = (out / 'efficiency.md').read_text()
    # CEM into the same folder on the goals of another --goal-seed: index 0 is another goal
    other = ef.study_config(['cem'], ['cem=16'], None, ['contain'], 2, seed=7)
    sim = Bowl()
    with pytest.raises(ValueError, match="contain goal 0: label 'cem' ran the goal .*, label "
                                         "'random' the goal .* one --goal-seed"):
        ef.run_study(other, out, simulator=sim, progress=False)
    assert sim.calls == 0 and not list((out / 'runs').glob('contain-cem-*'))  # before any run
    # the report of runs made apart is refused too, and nothing is written
    apart = ef.run_study(other, tmp_path / 'apart', simulator=Bowl(), progress=False)['runs']
    with pytest.raises(ValueError, match='one --goal-seed'):
        ef.save(first + apart, out)
    assert (out / 'efficiency.md').read_text() == before
    # the same goal index on two tasks is two goals, not a conflict
    ramp = ef.study_config(['cem'], ['cem=16'], None, ['ramp'], 2, seed=7)
    assert len(ef.run_study(ramp, out, simulator=Bowl(), progress=False)['runs']) == 2
