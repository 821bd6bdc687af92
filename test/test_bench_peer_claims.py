"""The claim against the peers (bench/peer_claims.py): the strongest peer and the oracle."""

import pytest
from benchscripts import load


@pytest.fixture(scope='module')
def claims():
    return load('peer_claims')


def _run(final: float, calls: int = 1000) -> dict:
    """Return a run whose best is 0 after its first 16 calls and ``final`` at ``calls``."""
    return {'calls': [16, calls], 'best': [0.0, final], 'goal': None}


def test_the_strongest_peer_covers_every_goal_and_the_oracle_takes_each_goals_best(claims):
    prior = {g: {'calls': [16, 64, 256], 'best': [-0.4, -0.5, -0.6], 'goal': None}
             for g in range(4)}
    by = {'diffusion_refine': prior,
          'cmaes': {g: _run(e) for g, e in enumerate([-0.55, -0.45, -0.45, -0.45])},
          'cem': {g: _run(-0.4, 500) for g in range(4)},
          'random': {g: _run(-0.52, 500) for g in range(4)},
          'bo': {1: _run(-0.9, 500)}}  # one goal only: the oracle's there, never the peer
    c = claims.task_claims(by, 'diffusion_refine', (64, 256))
    assert c['goals'] == 4 and c['goals_of']['bo'] == 1
    at64 = c['diff'][64]
    assert at64['cmaes']['mean'] == pytest.approx(-0.025)
    assert at64['random']['mean'] == pytest.approx(0.02)
    assert at64['bo']['n'] == 1
    # random search has the largest paired difference among the searches on all four goals
    assert at64['strongest peer']['peer'] == 'random'
    assert at64['strongest peer']['mean'] == pytest.approx(0.02)
    # the per-goal oracle: the best of every search that ran the goal, BO on goal 1
    assert at64['best of them']['mean'] == pytest.approx((0.05 + 0.4 + 0.02 + 0.02) / 4)
    assert c['diff'][256]['strongest peer']['mean'] == pytest.approx(-0.08)
    table = claims.markdown({'ramp': c}, 'diffusion_refine')
    assert '(0/4, random)' in table and '@256 minus the strongest peer' in table


def test_versus_pairs_two_labels_on_the_goals_both_ran_and_pools_the_tasks(claims):
    by_task = {'contain': {'bo': {0: _run(-0.5, 500), 1: _run(-0.3, 500)},
                           'cmaes': {g: _run(e) for g, e in enumerate([-0.4, -0.4, -0.9])}},
               'ramp': {'bo': {3: _run(-0.2, 500)}, 'cmaes': {3: _run(-0.1)}},
               'obstacle': {'cmaes': {0: _run(-0.1)}}}  # no BO there: no row
    d = claims.versus(by_task, 'bo', 'cmaes')
    assert sorted(d) == ['all', 'contain', 'ramp']
    assert d['contain']['n'] == 2 and d['contain']['mean'] == pytest.approx(0.0)
    assert d['contain']['lower'] == 1 and d['ramp']['mean'] == pytest.approx(-0.1)
    assert d['all']['n'] == 3 and d['all']['mean'] == pytest.approx(-0.1 / 3)
    assert claims.versus(by_task, 'bo', 'cem') == {}


def test_versus_on_the_command_line_checks_its_labels_before_any_output(claims, tmp_path,
                                                                        capsys):
    import json

    from diffdesign_ros.experiments.records import save_record

    for label, gi, calls, best in (('diffusion_refine', 0, [16, 64, 256], [-0.4, -0.5, -0.6]),
                                   ('cmaes', 0, [16, 1000], [0.0, -0.55]),
                                   ('bo', 0, [16, 500], [0.0, -0.45])):
        save_record(tmp_path / 'runs' / f'ramp-{label}-c{gi:02d}.json',
                    {'variant': 'ramp', 'label': label, 'goal': None},
                    {'calls': calls, 'best': best})
    out = tmp_path / 'claims.json'
    assert claims.main([str(tmp_path), '--versus', 'bo:nope', '--json', str(out)]) == 2
    printed = capsys.readouterr()
    assert 'no run of nope' in printed.err and printed.out == '' and not out.exists()
    assert claims.main([str(tmp_path), '--versus', 'bo:cmaes', '--json', str(out)]) == 0
    assert '== bo minus cmaes' in capsys.readouterr().out
    blob = json.loads(out.read_text())
    assert sorted(blob) == ['tasks', 'versus'] and sorted(blob['tasks']) == ['ramp']
    assert blob['versus']['bo:cmaes']['all']['mean'] == pytest.approx(0.1)
